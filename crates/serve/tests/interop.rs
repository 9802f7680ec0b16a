//! Manual interop check against the real Python client; ignored by default so that the suite
//! never needs Python. To run it:
//!
//! ```text
//! python -m venv /tmp/v && /tmp/v/bin/pip install openpi-client==0.1.2 typing_extensions
//! mkdir -p /tmp/interop   # then write /tmp/interop/py.msgpack with msgpack_numpy.packb(...)
//! STRATA_INTEROP_DIR=/tmp/interop cargo test -p strata-serve --test interop -- --ignored
//! ```
//!
//! It decodes `py.msgpack`, writes it back re-encoded as `py_roundtrip.msgpack` (which must
//! equal `py.msgpack` byte for byte) and writes `rust.msgpack`, a message with one array of
//! every dtype and one scalar of every dtype, for Python to `unpackb`.

use strata_serve::msgpack::{decode, encode, DType, Limits, NdArray, Value};

#[test]
#[ignore = "needs STRATA_INTEROP_DIR prepared by a Python peer"]
fn python_interop() {
    let dir = std::path::PathBuf::from(
        std::env::var("STRATA_INTEROP_DIR").expect("set STRATA_INTEROP_DIR"),
    );
    let py = std::fs::read(dir.join("py.msgpack")).expect("py.msgpack");
    let value = decode(&py, &Limits::default()).expect("decode py.msgpack");
    eprintln!("{value:#?}");
    std::fs::write(dir.join("py_roundtrip.msgpack"), encode(&value)).unwrap();

    let mut arrays = Vec::new();
    let mut scalars = Vec::new();
    for dtype in DType::ALL {
        // Element i is the value i (bool: i % 2), so Python can check with np.arange.
        let data: Vec<u8> = (0..6u8)
            .flat_map(|i| -> Vec<u8> {
                match dtype {
                    DType::Bool => vec![i % 2],
                    DType::U8 | DType::I8 => vec![i],
                    DType::U16 | DType::I16 => (i as u16).to_le_bytes().to_vec(),
                    DType::U32 | DType::I32 => (i as u32).to_le_bytes().to_vec(),
                    DType::U64 | DType::I64 => (i as u64).to_le_bytes().to_vec(),
                    DType::F16 => strata_serve::msgpack::f16::from_f32(i as f32)
                        .to_le_bytes()
                        .to_vec(),
                    DType::F32 => (i as f32).to_le_bytes().to_vec(),
                    DType::F64 => (i as f64).to_le_bytes().to_vec(),
                }
            })
            .collect();
        let one = data[dtype.itemsize()..2 * dtype.itemsize()].to_vec();
        arrays.push((
            dtype.numpy_str().to_string(),
            Value::NdArray(NdArray::new(dtype, vec![2, 3], data).unwrap()),
        ));
        scalars.push((
            dtype.numpy_str().to_string(),
            Value::NpScalar(NdArray::new(dtype, vec![], one).unwrap()),
        ));
    }
    let msg = Value::map([
        ("arrays", Value::Map(arrays)),
        ("scalars", Value::Map(scalars)),
        ("prompt", Value::String("pick up the fork".into())),
        (
            "nested",
            Value::map([("list", Value::Array(vec![Value::Int(-1), Value::Nil]))]),
        ),
    ]);
    std::fs::write(dir.join("rust.msgpack"), encode(&msg)).unwrap();
}
