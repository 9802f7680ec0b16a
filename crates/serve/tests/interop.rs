//! Byte-level interop with the real Python client (openpi-client 0.1.2's `msgpack_numpy`), run by
//! the test suite: `tests/openpi_client/msgpack_interop.py write` makes `py.msgpack` (every dtype
//! as array and scalar, strings, bytes, big ints, nesting); strata decodes it and writes it back
//! re-encoded as `py_roundtrip.msgpack` (which must equal `py.msgpack` byte for byte) and writes
//! `rust.msgpack`, a message with one array and one scalar of every dtype; `... check` verifies
//! both on the Python side. The Python comes from `tests/support/openpi_python.rs`.

use std::path::Path;
use std::process::Command;

use strata_serve::msgpack::{decode, encode, DType, Limits, NdArray, Value};

#[path = "../../../tests/support/openpi_python.rs"]
mod openpi_python;

const REPO: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");

fn run_peer(mode: &str, dir: &Path) {
    let python = openpi_python::openpi_python(Path::new(REPO));
    let out = Command::new(&python)
        .arg(Path::new(REPO).join("tests/openpi_client/msgpack_interop.py"))
        .arg(mode)
        .arg(dir)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {}: {e}", python.display()));
    assert!(
        out.status.success(),
        "msgpack_interop.py {mode} failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn python_interop() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    run_peer("write", dir);
    let py = std::fs::read(dir.join("py.msgpack")).expect("py.msgpack");
    let value = decode(&py, &Limits::default()).expect("decode py.msgpack");
    eprintln!("{value:#?}");
    std::fs::write(dir.join("py_roundtrip.msgpack"), encode(&value).unwrap()).unwrap();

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
    std::fs::write(dir.join("rust.msgpack"), encode(&msg).unwrap()).unwrap();
    run_peer("check", dir);
}
