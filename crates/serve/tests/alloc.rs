//! `decode` allocates in proportion to its input: hostile headers that claim billions of
//! entries, or nested headers that each claim the rest of the input, reserve almost nothing.
//! A counting global allocator measures the peak; this binary holds a single test so that no
//! other test allocates concurrently.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use strata_serve::msgpack::{decode, encode, Limits, NdArray, Value};

struct Counting;

static CURRENT: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // SAFETY: forwarded unchanged to the system allocator.
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            let now = CURRENT.fetch_add(layout.size(), Ordering::SeqCst) + layout.size();
            PEAK.fetch_max(now, Ordering::SeqCst);
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `alloc` above with this layout.
        unsafe { System.dealloc(ptr, layout) };
        CURRENT.fetch_sub(layout.size(), Ordering::SeqCst);
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Peak bytes allocated above the starting level while `f` runs.
fn peak_during<R>(f: impl FnOnce() -> R) -> (R, usize) {
    let base = CURRENT.load(Ordering::SeqCst);
    PEAK.store(base, Ordering::SeqCst);
    let r = f();
    (r, PEAK.load(Ordering::SeqCst) - base)
}

#[test]
fn decode_allocation_is_bounded_by_input() {
    let limits = Limits::default();

    let mut hostile: Vec<Vec<u8>> = vec![
        vec![0xdd, 0xff, 0xff, 0xff, 0xff],
        vec![0xdf, 0xff, 0xff, 0xff, 0xff],
        vec![0xc6, 0xff, 0xff, 0xff, 0xff],
        vec![0xdb, 0xff, 0xff, 0xff, 0xff],
    ];
    // 64 nested array32 headers each claiming the rest of the input (legal claims), then junk.
    let mut chain = Vec::new();
    for i in 0..64u32 {
        chain.push(0xdd);
        chain.extend_from_slice(&(5 * (63 - i) + 1).to_be_bytes());
    }
    chain.push(0xc1);
    hostile.push(chain);
    // An ndarray whose shape claims 2^40 float64s with 4 bytes of data.
    let mut nd = encode(&Value::NdArray(
        NdArray::from_u8(&[4], &[1, 2, 3, 4]).unwrap(),
    ))
    .unwrap();
    let at = nd.windows(7).position(|w| w == b"\xc4\x05shape").unwrap() + 7;
    nd.truncate(at);
    nd.extend_from_slice(&[0x91, 0xcf, 0, 0, 1, 0, 0, 0, 0, 0]);
    hostile.push(nd);

    for input in &hostile {
        let (r, peak) = peak_during(|| decode(input, &limits));
        eprintln!("hostile input of {} bytes: peak {peak} bytes", input.len());
        assert!(r.is_err());
        assert!(
            peak < 16 << 10,
            "{} bytes of input made decode allocate {peak} bytes",
            input.len()
        );
    }

    // A real 1 MiB image costs about one copy of its bytes.
    let img = Value::map([(
        "observation/image",
        Value::NdArray(NdArray::from_u8(&[512, 683, 3], &vec![7u8; 512 * 683 * 3]).unwrap()),
    )]);
    let bytes = encode(&img).unwrap();
    let (r, peak) = peak_during(|| decode(&bytes, &limits));
    eprintln!("image message of {} bytes: peak {peak} bytes", bytes.len());
    assert_eq!(r.unwrap(), img);
    assert!(
        peak < bytes.len() + (64 << 10),
        "{} bytes of input, peak {peak}",
        bytes.len()
    );
}
