//! Tests of the openpi msgpack codec. The `*_HEX` fixtures are the bytes that
//! `openpi_client.msgpack_numpy.packb` (openpi-client 0.1.2, msgpack 1.2.4, numpy 1.26.4)
//! produced for the Python objects quoted above each; the other inputs are built by hand.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::time::{Duration, Instant};

use strata_serve::msgpack::{
    decode, encode, f16, DType, DTypeError, DecodeError, DecodeErrorKind, EncodeError, Limits,
    NdArray, Value,
};

fn hex(s: &str) -> Vec<u8> {
    assert!(s.len().is_multiple_of(2));
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
        .collect()
}

fn dec(bytes: &[u8]) -> Result<Value, DecodeError> {
    decode(bytes, &Limits::default())
}

fn dec_err(bytes: &[u8]) -> DecodeError {
    match dec(bytes) {
        Ok(v) => panic!("expected an error, decoded {v:?}"),
        Err(e) => e,
    }
}

fn arr<T: strata_serve::msgpack::Element>(shape: &[usize], v: &[T]) -> Value {
    Value::NdArray(NdArray::from_slice(shape, v).unwrap())
}

fn scalar<T: strata_serve::msgpack::Element>(v: T) -> Value {
    Value::NpScalar(NdArray::scalar(v))
}

fn s(x: &str) -> Value {
    Value::String(x.into())
}

/// msgpack bytes of a marker map, built by hand: `{bin key: value, ...}`.
fn marker_map(entries: &[(&[u8], Vec<u8>)]) -> Vec<u8> {
    let mut out = vec![0x80 | entries.len() as u8];
    for (k, v) in entries {
        out.push(0xc4);
        out.push(k.len() as u8);
        out.extend_from_slice(k);
        out.extend_from_slice(v);
    }
    out
}

fn str_bytes(x: &str) -> Vec<u8> {
    let mut out = vec![0xa0 | x.len() as u8];
    out.extend_from_slice(x.as_bytes());
    out
}

fn bin_bytes(b: &[u8]) -> Vec<u8> {
    let mut out = vec![0xc4, b.len() as u8];
    out.extend_from_slice(b);
    out
}

/// An ndarray map as openpi emits it, with a free-form dtype and shape (shape given as raw
/// msgpack bytes so that tests can lie).
fn raw_ndarray(data: &[u8], dtype: &str, shape_bytes: Vec<u8>) -> Vec<u8> {
    marker_map(&[
        (b"__ndarray__", vec![0xc3]),
        (b"data", bin_bytes(data)),
        (b"dtype", str_bytes(dtype)),
        (b"shape", shape_bytes),
    ])
}

// ---------------------------------------------------------------------------------------------
// Golden bytes from openpi's packer
// ---------------------------------------------------------------------------------------------

const OBS_HEX: &str = concat!(
    "83b16f62736572766174696f6e2f696d61676584c40b5f5f6e6461727261795f5fc3c40464617461c40c0001",
    "02030405060708090a0bc4056474797065a37c7531c405736861706593020203b16f62736572766174696f6e",
    "2f737461746584c40b5f5f6e6461727261795f5fc3c40464617461c40c0000003f000080bf00001040c40564",
    "74797065a33c6634c40573686170659103a670726f6d7074b07069636b2075702074686520666f726b",
);

const RESP_HEX: &str = concat!(
    "83a7616374696f6e7384c40b5f5f6e6461727261795f5fc3c40464617461c430000000000000f03f00000000",
    "00000040000000000000084000000000000012c00000000000000000fca9f1d24d62503fc4056474797065a3",
    "3c6638c4057368617065920302ad706f6c6963795f74696d696e6781a8696e6665725f6d73cb402900000000",
    "0000a16e03",
);

const BIG_HEX: &str = concat!(
    "89d92873737373737373737373737373737373737373737373737373737373737373737373737373737373da",
    "012c787878787878787878787878787878787878787878787878787878787878787878787878787878787878",
    "7878787878787878787878787878787878787878787878787878787878787878787878787878787878787878",
    "7878787878787878787878787878787878787878787878787878787878787878787878787878787878787878",
    "7878787878787878787878787878787878787878787878787878787878787878787878787878787878787878",
    "7878787878787878787878787878787878787878787878787878787878787878787878787878787878787878",
    "7878787878787878787878787878787878787878787878787878787878787878787878787878787878787878",
    "7878787878787878787878787878787878787878787878787878787878787878787878787878a16bdc001400",
    "0102030405060708090a0b0c0d0e0f10111213a36e65679affe0d0dfd080d1ff7fd18000d2ffff7fffd28000",
    "0000d3ffffffff7fffffffd38000000000000000a3706f73997fcc80ccffcd0100cdffffce00010000ceffff",
    "ffffcf0000000100000000cfffffffffffffffffa16284c40b5f5f6e6461727261795f5fc3c40464617461c5",
    "0258000000000000000000000000000000000000000000000000000000000000000000000000000000000000",
    "0000000000000000000000000000000000000000000000000000000000000000000000000000000000000000",
    "0000000000000000000000000000000000000000000000000000000000000000000000000000000000000000",
    "0000000000000000000000000000000000000000000000000000000000000000000000000000000000000000",
    "0000000000000000000000000000000000000000000000000000000000000000000000000000000000000000",
    "0000000000000000000000000000000000000000000000000000000000000000000000000000000000000000",
    "0000000000000000000000000000000000000000000000000000000000000000000000000000000000000000",
    "0000000000000000000000000000000000000000000000000000000000000000000000000000000000000000",
    "0000000000000000000000000000000000000000000000000000000000000000000000000000000000000000",
    "0000000000000000000000000000000000000000000000000000000000000000000000000000000000000000",
    "0000000000000000000000000000000000000000000000000000000000000000000000000000000000000000",
    "0000000000000000000000000000000000000000000000000000000000000000000000000000000000000000",
    "0000000000000000000000000000000000000000000000000000000000000000000000000000000000000000",
    "000000000000000000000000000000000000000000000000000000000000c4056474797065a33c6932c40573",
    "6861706591cd012ca16dde0010a13000a13101a13202a13303a13404a13505a13606a13707a13808a13909a2",
    "31300aa231310ba231320ca231330da231340ea231350fa166cb3ff0000000000000a174c3a36e696cc0",
);

const EMPTY_HEX: &str = concat!(
    "82a16584c40b5f5f6e6461727261795f5fc3c40464617461c400c4056474797065a33c6638c4057368617065",
    "93020003a5626f6f6c7384c40b5f5f6e6461727261795f5fc3c40464617461c403010001c4056474797065a3",
    "7c6231c40573686170659103",
);

const SCALARS_HEX: &str = concat!(
    "9883c40d5f5f6e7067656e657269635f5fc3c40464617461c2c4056474797065a37c623183c40d5f5f6e7067",
    "656e657269635f5fc3c40464617461f9c4056474797065a37c693183c40d5f5f6e7067656e657269635f5fc3",
    "c40464617461cdffffc4056474797065a33c753283c40d5f5f6e7067656e657269635f5fc3c40464617461d2",
    "80000000c4056474797065a33c693483c40d5f5f6e7067656e657269635f5fc3c40464617461cfffffffffff",
    "ffffffc4056474797065a33c753883c40d5f5f6e7067656e657269635f5fc3c40464617461cf7fffffffffff",
    "ffffc4056474797065a33c6938cbbfd000000000000083c40d5f5f6e7067656e657269635f5fc3c404646174",
    "61cb400c000000000000c4056474797065a33c6634",
);

/// `{"observation/image": np.arange(12, dtype=np.uint8).reshape(2, 2, 3),
///   "observation/state": np.array([0.5, -1.0, 2.25], dtype=np.float32),
///   "prompt": "pick up the fork"}`
fn obs_value() -> Value {
    Value::map([
        (
            "observation/image",
            arr(&[2, 2, 3], &(0u8..12).collect::<Vec<_>>()),
        ),
        ("observation/state", arr(&[3], &[0.5f32, -1.0, 2.25])),
        ("prompt", s("pick up the fork")),
    ])
}

/// `{"actions": np.array([[1.0, 2.0], [3.0, -4.5], [0.0, 1e-3]]),
///   "policy_timing": {"infer_ms": 12.5}, "n": 3}`
fn resp_value() -> Value {
    Value::map([
        (
            "actions",
            arr(&[3, 2], &[1.0f64, 2.0, 3.0, -4.5, 0.0, 1e-3]),
        ),
        (
            "policy_timing",
            Value::map([("infer_ms", Value::Float(12.5))]),
        ),
        ("n", Value::Int(3)),
    ])
}

/// `{"s" * 40: "x" * 300, "k": list(range(20)), "neg": [...], "pos": [...],
///   "b": np.zeros(300, dtype=np.int16), "m": {str(i): i for i in range(16)},
///   "f": 1.0, "t": True, "nil": None}`: every header width msgpack-python picks.
fn big_value() -> Value {
    let neg = [
        -1i64,
        -32,
        -33,
        -128,
        -129,
        -32768,
        -32769,
        -(1 << 31),
        -(1 << 31) - 1,
        i64::MIN,
    ];
    let pos = [127u64, 128, 255, 256, 65535, 65536, (1 << 32) - 1, 1 << 32];
    let mut pos: Vec<Value> = pos.iter().map(|&p| Value::Int(p as i64)).collect();
    pos.push(Value::UInt(u64::MAX));
    Value::map([
        ("s".repeat(40), s(&"x".repeat(300))),
        ("k".into(), Value::Array((0..20).map(Value::Int).collect())),
        (
            "neg".into(),
            Value::Array(neg.iter().map(|&n| Value::Int(n)).collect()),
        ),
        ("pos".into(), Value::Array(pos)),
        ("b".into(), arr(&[300], &[0i16; 300])),
        (
            "m".into(),
            Value::map((0..16).map(|i| (i.to_string(), Value::Int(i)))),
        ),
        ("f".into(), Value::Float(1.0)),
        ("t".into(), Value::Bool(true)),
        ("nil".into(), Value::Nil),
    ])
}

/// `{"e": np.zeros((2, 0, 3)), "bools": np.array([True, False, True])}`
fn empty_value() -> Value {
    Value::map([
        ("e", arr::<f64>(&[2, 0, 3], &[])),
        ("bools", arr(&[3], &[true, false, true])),
    ])
}

/// `[np.bool_(False), np.int8(-7), np.uint16(65535), np.int32(-2**31), np.uint64(2**64-1),
///   np.int64(2**63-1), np.float64(-0.25), np.float32(3.5)]`. `np.float64` subclasses
/// `float`, so upstream packs it as a plain float.
fn scalars_value() -> Value {
    Value::Array(vec![
        scalar(false),
        scalar(-7i8),
        scalar(65535u16),
        scalar(i32::MIN),
        scalar(u64::MAX),
        scalar(i64::MAX),
        Value::Float(-0.25),
        scalar(3.5f32),
    ])
}

#[test]
fn golden_bytes_decode_and_encode_exactly() {
    let cases = [
        ("OBS", OBS_HEX, obs_value()),
        ("RESP", RESP_HEX, resp_value()),
        ("BIG", BIG_HEX, big_value()),
        ("EMPTY", EMPTY_HEX, empty_value()),
        ("SCALARS", SCALARS_HEX, scalars_value()),
    ];
    for (name, h, expected) in cases {
        let bytes = hex(h);
        assert_eq!(dec(&bytes).unwrap(), expected, "{name}: decode");
        assert_eq!(
            encode(&expected).unwrap(),
            bytes,
            "{name}: encode must match openpi's packer"
        );
    }
}

#[test]
fn golden_small_packer_outputs() {
    // `packb({"a": np.array([1.5, 2], dtype="<f4")})`
    let a = hex(concat!(
        "81a16184c40b5f5f6e6461727261795f5fc3c40464617461c4080000c03f00000040",
        "c4056474797065a33c6634c40573686170659102"
    ));
    let v = Value::map([("a", arr(&[2], &[1.5f32, 2.0]))]);
    assert_eq!(dec(&a).unwrap(), v);
    assert_eq!(encode(&v).unwrap(), a);

    // `packb(np.array(3.0))`: a 0-d array is an ndarray with shape [], not a scalar.
    let zero_d = hex(concat!(
        "84c40b5f5f6e6461727261795f5fc3c40464617461c4080000000000000840",
        "c4056474797065a33c6638c405736861706590"
    ));
    let v =
        Value::NdArray(NdArray::new(DType::F64, vec![], 3.0f64.to_le_bytes().to_vec()).unwrap());
    assert_eq!(dec(&zero_d).unwrap(), v);
    assert_eq!(encode(&v).unwrap(), zero_d);

    // `packb(np.float32(1.5))`, `np.uint8(200)`, `np.bool_(True)`, `np.int64(-5)`,
    // `np.float16(0.5)`: `data` is `obj.item()`.
    let generic = "83c40d5f5f6e7067656e657269635f5fc3c40464617461";
    let cases: [(&str, Value); 5] = [
        ("cb3ff8000000000000c4056474797065a33c6634", scalar(1.5f32)),
        ("ccc8c4056474797065a37c7531", scalar(200u8)),
        ("c3c4056474797065a37c6231", scalar(true)),
        ("fbc4056474797065a33c6938", scalar(-5i64)),
        (
            "cb3fe0000000000000c4056474797065a33c6632",
            scalar(f16::from_f32(0.5)),
        ),
    ];
    for (tail, v) in cases {
        let bytes = hex(&format!("{generic}{tail}"));
        assert_eq!(dec(&bytes).unwrap(), v, "{tail}");
        assert_eq!(encode(&v).unwrap(), bytes, "{tail}");
    }
}

// ---------------------------------------------------------------------------------------------
// Round trips
// ---------------------------------------------------------------------------------------------

fn round_trip(v: &Value) {
    let bytes = encode(v).unwrap();
    assert_eq!(&dec(&bytes).unwrap(), v, "round trip of {v:?}");
}

#[test]
fn every_dtype_round_trips_as_array_and_scalar() {
    for dtype in DType::ALL {
        let n = 6;
        // Deterministic bytes; for floats keep them finite so `==` works.
        let data: Vec<u8> = match dtype {
            DType::Bool => (0..n).map(|i| (i % 2) as u8).collect(),
            DType::F16 => (0..n)
                .flat_map(|i| f16::from_f32(i as f32 - 2.5).to_le_bytes())
                .collect(),
            DType::F32 => (0..n)
                .flat_map(|i| (i as f32 * 1.25 - 3.0).to_le_bytes())
                .collect(),
            DType::F64 => (0..n)
                .flat_map(|i| (i as f64 * -0.1).to_le_bytes())
                .collect(),
            _ => (0..n * dtype.itemsize())
                .map(|i| (i * 37 + 11) as u8)
                .collect(),
        };
        for shape in [vec![2, 3], vec![6], vec![1, 2, 1, 3]] {
            let a = NdArray::new(dtype, shape, data.clone()).unwrap();
            round_trip(&Value::NdArray(a));
        }
        round_trip(&Value::NdArray(
            NdArray::new(dtype, vec![0, 4], vec![]).unwrap(),
        ));
        let one = data[..dtype.itemsize()].to_vec();
        round_trip(&Value::NdArray(
            NdArray::new(dtype, vec![], one.clone()).unwrap(),
        ));
        let sc = Value::NpScalar(NdArray::new(dtype, vec![], one).unwrap());
        if dtype == DType::F64 {
            // Upstream packs np.float64 as a plain float.
            assert!(matches!(
                dec(&encode(&sc).unwrap()).unwrap(),
                Value::Float(_)
            ));
        } else {
            round_trip(&sc);
        }
        assert_eq!(DType::parse(dtype.numpy_str()), Ok(dtype));
    }
    // Scalar extremes.
    for v in [
        scalar(u8::MAX),
        scalar(i8::MIN),
        scalar(u16::MAX),
        scalar(i16::MIN),
        scalar(u32::MAX),
        scalar(i32::MIN),
        scalar(u64::MAX),
        scalar(i64::MIN),
        scalar(f32::MAX),
        scalar(f32::NEG_INFINITY),
        scalar(f16::MAX),
        scalar(false),
    ] {
        round_trip(&v);
    }
}

#[test]
fn nested_maps_and_plain_values_round_trip() {
    let v = Value::map([
        ("observation", obs_value()),
        (
            "list",
            Value::Array(vec![
                Value::Nil,
                Value::Bool(false),
                Value::Int(-1),
                Value::Int(1 << 40),
                Value::UInt(u64::MAX),
                Value::Float(-1.5e300),
                Value::Binary(vec![0, 1, 255]),
                s("ünïcødé"),
                Value::Array(vec![]),
                Value::Map(vec![]),
                big_value(),
            ]),
        ),
        ("a key with spaces", Value::map([("deep", resp_value())])),
        ("long", Value::Binary(vec![7; 70_000])),
        ("longstr", s(&"y".repeat(70_000))),
        (
            "many",
            Value::Array((0..70_000).map(|i| Value::Int(i - 35_000)).collect()),
        ),
    ]);
    round_trip(&v);
}

#[test]
fn conversions_and_accessors() {
    let a = NdArray::from_f32(&[2, 2], &[1.0, -2.0, 3.5, 4.0]).unwrap();
    assert_eq!(a.to_f32_vec(), vec![1.0, -2.0, 3.5, 4.0]);
    assert_eq!(a.to_vec::<f32>().unwrap(), vec![1.0, -2.0, 3.5, 4.0]);
    assert_eq!(a.len(), 4);
    assert_eq!(a.ndim(), 2);
    let err = a.to_vec::<f64>().unwrap_err().to_string();
    assert_eq!(err, "expected dtype <f8, array has <f4");
    assert!(a.expect_shape(&[2, 2]).is_ok());
    assert_eq!(
        a.expect_shape(&[4]).unwrap_err().to_string(),
        "expected shape [4], array has [2, 2]"
    );

    let img = NdArray::from_u8(&[1, 2, 3], &[0, 1, 2, 253, 254, 255]).unwrap();
    assert_eq!(img.as_u8().unwrap(), &[0, 1, 2, 253, 254, 255]);
    assert_eq!(img.to_f32_vec(), vec![0.0, 1.0, 2.0, 253.0, 254.0, 255.0]);
    assert!(a.as_u8().is_err());

    for (v, want) in [
        (arr(&[3], &[true, false, true]), vec![1.0f32, 0.0, 1.0]),
        (arr(&[2], &[-3i8, 100]), vec![-3.0, 100.0]),
        (arr(&[2], &[65535u16, 7]), vec![65535.0, 7.0]),
        (arr(&[2], &[-40000i32, 1]), vec![-40000.0, 1.0]),
        (arr(&[2], &[u64::MAX, 3]), vec![u64::MAX as f32, 3.0]),
        (arr(&[2], &[i64::MIN, -3]), vec![i64::MIN as f32, -3.0]),
        (arr(&[1], &[f16::from_f32(0.5)]), vec![0.5]),
        (arr(&[2], &[0.1f64, 1e40]), vec![0.1f32, f32::INFINITY]),
    ] {
        assert_eq!(v.try_ndarray().unwrap().to_f32_vec(), want);
    }
    assert_eq!(
        arr(&[1], &[-7i16]).try_ndarray().unwrap().to_f64_vec(),
        vec![-7.0]
    );

    assert_eq!(
        NdArray::from_f32(&[3], &[1.0]).unwrap_err().to_string(),
        "shape [3] holds 3 elements, 1 values were given"
    );
    assert!(NdArray::new(DType::F32, vec![2], vec![0; 7]).is_err());
    assert!(NdArray::new(DType::U8, vec![usize::MAX, 2], vec![]).is_err());

    let obs = obs_value();
    assert_eq!(
        obs.try_get("prompt").unwrap().try_str().unwrap(),
        "pick up the fork"
    );
    let state = obs
        .try_get("observation/state")
        .unwrap()
        .try_ndarray()
        .unwrap();
    assert_eq!(state.shape(), &[3]);
    let missing = obs.try_get("state").unwrap_err().to_string();
    assert!(missing.contains("missing key \"state\""), "{missing}");
    assert!(missing.contains("observation/image"), "{missing}");
    assert_eq!(
        obs.try_get("prompt")
            .unwrap()
            .try_ndarray()
            .unwrap_err()
            .to_string(),
        "expected ndarray, found string"
    );
    assert_eq!(Value::Int(3).as_f64(), Some(3.0));
    assert_eq!(Value::UInt(u64::MAX).as_i64(), None);
    assert!(obs.get("nope").is_none());
}

#[test]
fn dtype_parsing() {
    assert_eq!(DType::parse("=f4"), Ok(DType::F32));
    assert_eq!(DType::parse("f8"), Ok(DType::F64));
    assert_eq!(DType::parse("<u1"), Ok(DType::U8));
    assert_eq!(
        DType::parse(">u1"),
        Ok(DType::U8),
        "byte order is moot for one byte"
    );
    assert_eq!(
        DType::parse(">f4"),
        Err(DTypeError::BigEndian(">f4".into()))
    );
    assert_eq!(
        DType::parse("!i8"),
        Err(DTypeError::BigEndian("!i8".into()))
    );
    assert_eq!(DType::parse("|O"), Err(DTypeError::Refused("|O".into())));
    assert_eq!(DType::parse("<c8"), Err(DTypeError::Refused("<c8".into())));
    assert_eq!(DType::parse("|V4"), Err(DTypeError::Refused("|V4".into())));
    assert_eq!(DType::parse("<U5"), Err(DTypeError::Unknown("<U5".into())));
    assert_eq!(DType::parse(""), Err(DTypeError::Unknown("".into())));
    assert_eq!(
        DType::parse("<f16"),
        Err(DTypeError::Unknown("<f16".into()))
    );
}

// ---------------------------------------------------------------------------------------------
// Errors
// ---------------------------------------------------------------------------------------------

/// `{"observation": {"image": <ndarray bytes>}}`
fn nest(inner: Vec<u8>) -> Vec<u8> {
    let mut out = vec![0x81];
    out.extend(str_bytes("observation"));
    out.push(0x81);
    out.extend(str_bytes("image"));
    out.extend(inner);
    out
}

#[test]
fn lying_shapes_are_errors_with_paths() {
    // 8 bytes of data, shape [3] of <f4 needs 12.
    let e = dec_err(&nest(raw_ndarray(&[0; 8], "<f4", vec![0x91, 0x03])));
    assert_eq!(e.path, "$.observation.image.shape");
    assert!(
        matches!(
            e.kind,
            DecodeErrorKind::ShapeMismatch {
                expected: 12,
                actual: 8,
                ..
            }
        ),
        "{e}"
    );
    assert_eq!(
        e.to_string(),
        "$.observation.image.shape: shape [3] with dtype <f4 needs 12 bytes, data has 8 (at byte 20)"
    );
    // More data than the shape needs (numpy would accept a larger buffer; we do not).
    let e = dec_err(&raw_ndarray(&[0; 9], "|u1", vec![0x92, 0x02, 0x04]));
    assert!(
        matches!(e.kind, DecodeErrorKind::ShapeMismatch { .. }),
        "{e}"
    );
    // Product overflows: [2^62, 2^62] and [u64::MAX] with itemsize 8.
    let mut big = vec![0x92];
    for _ in 0..2 {
        big.push(0xcf);
        big.extend_from_slice(&(1u64 << 62).to_be_bytes());
    }
    let e = dec_err(&raw_ndarray(&[0; 4], "|u1", big));
    assert!(
        matches!(e.kind, DecodeErrorKind::ShapeOverflow { .. }),
        "{e}"
    );
    let mut huge = vec![0x91, 0xcf];
    huge.extend_from_slice(&u64::MAX.to_be_bytes());
    let e = dec_err(&raw_ndarray(&[], "<f8", huge));
    assert!(
        matches!(e.kind, DecodeErrorKind::ShapeOverflow { .. }),
        "{e}"
    );
    // A zero dimension with data: product 0, data 4.
    let e = dec_err(&raw_ndarray(
        &[0; 4],
        "|u1",
        vec![
            0x92, 0x00, 0xcf, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff,
        ],
    ));
    assert!(
        matches!(e.kind, DecodeErrorKind::ShapeMismatch { expected: 0, .. }),
        "{e}"
    );
    // Negative and non-integer dimensions, non-array shape, too many dims.
    let e = dec_err(&raw_ndarray(&[0; 4], "|u1", vec![0x91, 0xff]));
    assert_eq!(e.kind, DecodeErrorKind::NegativeDim(-1));
    let e = dec_err(&raw_ndarray(&[0; 4], "|u1", vec![0x91, 0xc3]));
    assert!(
        matches!(e.kind, DecodeErrorKind::FieldType { found: "bool", .. }),
        "{e}"
    );
    let e = dec_err(&raw_ndarray(&[0; 4], "|u1", vec![0x04]));
    assert!(
        matches!(e.kind, DecodeErrorKind::FieldType { found: "int", .. }),
        "{e}"
    );
    let mut dims = vec![0xdc, 0x00, 33];
    dims.extend([1u8; 33]);
    let e = dec_err(&raw_ndarray(&[0], "|u1", dims));
    assert_eq!(e.kind, DecodeErrorKind::TooManyDims(33));
}

#[test]
fn bad_ndarray_fields() {
    // Unknown, big-endian and refused dtypes name the dtype and the path.
    let e = dec_err(&nest(raw_ndarray(&[0; 8], "<U2", vec![0x91, 0x01])));
    assert_eq!(e.path, "$.observation.image.dtype");
    assert!(e.to_string().contains("\"<U2\""), "{e}");
    let e = dec_err(&raw_ndarray(&[0; 4], ">f4", vec![0x91, 0x01]));
    assert_eq!(
        e.kind,
        DecodeErrorKind::DType(DTypeError::BigEndian(">f4".into()))
    );
    assert!(e.to_string().contains("big-endian dtype \">f4\""), "{e}");
    let e = dec_err(&raw_ndarray(&[0; 8], "|O", vec![0x91, 0x01]));
    assert_eq!(
        e.kind,
        DecodeErrorKind::DType(DTypeError::Refused("|O".into()))
    );
    // `=` is native = little-endian here.
    let ok = dec(&raw_ndarray(&[0, 0, 128, 63], "=f4", vec![0x91, 0x01])).unwrap();
    assert_eq!(ok.try_ndarray().unwrap().to_f32_vec(), vec![1.0]);
    // dtype as bin is accepted (np.dtype(b"<f4") works).
    let ok = marker_map(&[
        (b"__ndarray__", vec![0xc3]),
        (b"data", bin_bytes(&[0, 0, 128, 63])),
        (b"dtype", bin_bytes(b"<f4")),
        (b"shape", vec![0x91, 0x01]),
    ]);
    assert!(dec(&ok).is_ok());

    // Missing fields, wrong types.
    let no_data = marker_map(&[
        (b"__ndarray__", vec![0xc3]),
        (b"dtype", str_bytes("<f4")),
        (b"shape", vec![0x90]),
    ]);
    assert_eq!(
        dec_err(&no_data).kind,
        DecodeErrorKind::MissingField("data")
    );
    let str_data = marker_map(&[
        (b"__ndarray__", vec![0xc3]),
        (b"data", str_bytes("abcd")),
        (b"dtype", str_bytes("<f4")),
        (b"shape", vec![0x91, 0x01]),
    ]);
    let e = dec_err(&str_data);
    assert_eq!(e.path, "$.data");
    assert!(
        matches!(
            e.kind,
            DecodeErrorKind::FieldType {
                found: "string",
                ..
            }
        ),
        "{e}"
    );

    // Scalars: out of range, wrong type.
    let sc = |data: Vec<u8>, dtype: &str| {
        marker_map(&[
            (b"__npgeneric__", vec![0xc3]),
            (b"data", data),
            (b"dtype", str_bytes(dtype)),
        ])
    };
    let e = dec_err(&sc(vec![0xcd, 0x01, 0x2c], "|u1"));
    assert_eq!(
        e.to_string(),
        "$.data: scalar 300 does not fit dtype |u1 (at byte 0)"
    );
    let e = dec_err(&sc(vec![0xff], "<u4"));
    assert!(
        matches!(e.kind, DecodeErrorKind::ScalarOutOfRange { .. }),
        "{e}"
    );
    let e = dec_err(&sc(vec![0xcb, 0, 0, 0, 0, 0, 0, 0, 0], "<i4"));
    assert!(
        matches!(e.kind, DecodeErrorKind::FieldType { found: "float", .. }),
        "{e}"
    );
    let e = dec_err(&sc(bin_bytes(&[0, 0, 0, 0]), "<f4"));
    assert!(
        matches!(
            e.kind,
            DecodeErrorKind::FieldType {
                found: "binary",
                ..
            }
        ),
        "{e}"
    );
    assert_eq!(dec(&sc(vec![0x02], "<f4")).unwrap(), scalar(2.0f32));
    assert_eq!(dec(&sc(vec![0xc3], "<i8")).unwrap(), scalar(1i64));

    // String-keyed markers are plain maps, as upstream (`b"__ndarray__" in obj`).
    let mut strkeyed = vec![0x81];
    strkeyed.extend(str_bytes("__ndarray__"));
    strkeyed.push(0xc3);
    assert_eq!(
        dec(&strkeyed).unwrap(),
        Value::map([("__ndarray__", Value::Bool(true))])
    );
}

#[test]
fn non_string_keys_are_named() {
    let key_err = |key: &[u8]| {
        let mut b = vec![0x81];
        b.extend(str_bytes("a"));
        b.push(0x81);
        b.extend_from_slice(key);
        b.push(0xc0);
        dec_err(&b)
    };
    let e = key_err(&[0x05]);
    assert_eq!(
        e.to_string(),
        "$.a: map keys must be strings, found integer 5 (at byte 4)"
    );
    assert!(key_err(&[0xd0, 0x80]).to_string().contains("integer -128"));
    assert!(key_err(&[0xc0]).to_string().contains("found nil"));
    assert!(key_err(&[0xc2]).to_string().contains("found bool false"));
    assert!(key_err(&[0xcb, 0x3f, 0xf8, 0, 0, 0, 0, 0, 0])
        .to_string()
        .contains("float 1.5"));
    assert!(key_err(&[0x90]).to_string().contains("found an array"));
    assert!(key_err(&[0x80]).to_string().contains("found a map"));
    let e = key_err(&[0xc4, 0x03, b'f', b'o', b'o']);
    assert_eq!(
        e.kind,
        DecodeErrorKind::NonStringKey("binary b\"foo\"".into())
    );
    // Duplicates.
    let mut dup = vec![0x83];
    for k in ["x", "y", "x"] {
        dup.extend(str_bytes(k));
        dup.push(0x01);
    }
    let e = dec_err(&dup);
    assert_eq!(e.kind, DecodeErrorKind::DuplicateKey("\"x\"".into()));
    assert_eq!(e.offset, 7, "the second occurrence");
}

#[test]
fn malformed_input() {
    // Every strict prefix of a valid message is a truncation error.
    let full = hex(OBS_HEX);
    for n in 0..full.len() {
        let e = dec_err(&full[..n]);
        assert!(
            matches!(
                e.kind,
                DecodeErrorKind::Truncated { .. } | DecodeErrorKind::LengthExceedsInput { .. }
            ),
            "prefix {n}: {e}"
        );
    }
    let e = dec_err(&[0x92, 0x01, 0xcd, 0x01]);
    assert_eq!(e.path, "$[1]");
    assert_eq!(
        e.to_string(),
        "$[1]: input ends early: needed 2 more bytes, 1 left (at byte 3)"
    );
    // Trailing bytes, reserved byte, ext types, invalid UTF-8.
    assert_eq!(
        dec_err(&[0xc0, 0xc0]).kind,
        DecodeErrorKind::TrailingBytes { count: 1 }
    );
    assert_eq!(dec_err(&[0xc1]).kind, DecodeErrorKind::ReservedMarker);
    assert_eq!(
        dec_err(&[0xd4, 0xff, 0x00]).kind,
        DecodeErrorKind::UnsupportedExt(-1)
    );
    assert_eq!(
        dec_err(&[0xc7, 0x01, 0x05, 0x00]).kind,
        DecodeErrorKind::UnsupportedExt(5)
    );
    assert_eq!(
        dec_err(&[0xa2, 0xc3, 0x28]).kind,
        DecodeErrorKind::InvalidUtf8
    );
    // A float32 is accepted and widened.
    assert_eq!(dec(&[0xca, 0x3f, 0xc0, 0, 0]).unwrap(), Value::Float(1.5));
}

#[test]
fn depth_limit() {
    let nested = |depth: usize| {
        let mut b = vec![0x91; depth];
        b.push(0xc0);
        b
    };
    let limits = Limits::default();
    assert_eq!(limits.max_depth, 64);
    assert!(decode(&nested(64), &limits).is_ok());
    let e = decode(&nested(65), &limits).unwrap_err();
    assert_eq!(e.kind, DecodeErrorKind::TooDeep { max: 64 });
    assert!(e.path.starts_with("$[0][0]"), "{}", e.path);
    // Maps count too, and a deep hostile input fails quickly and without overflowing the stack.
    let mut maps = Vec::new();
    for _ in 0..100_000 {
        maps.push(0x81);
        maps.extend(str_bytes("k"));
    }
    maps.push(0xc0);
    let e = dec_err(&maps);
    assert_eq!(e.kind, DecodeErrorKind::TooDeep { max: 64 });
    assert_eq!(e.offset, 64 * 3);
}

/// Hostile input must be refused (how little it allocates is `tests/alloc.rs`'s job; timing is
/// for benchmarks, not tests).
fn fast_err(bytes: &[u8], limits: &Limits) -> DecodeError {
    decode(bytes, limits).unwrap_err()
}

#[test]
fn huge_declared_lengths_fail_fast() {
    let l = Limits::default();
    let exceeds = |e: &DecodeError| {
        matches!(
            e.kind,
            DecodeErrorKind::LengthExceedsInput { .. } | DecodeErrorKind::Truncated { .. }
        )
    };
    for bytes in [
        vec![0xdd, 0xff, 0xff, 0xff, 0xff],       // array32 of 2^32-1
        vec![0xdf, 0xff, 0xff, 0xff, 0xff],       // map32
        vec![0xc6, 0xff, 0xff, 0xff, 0xff, 0x00], // bin32
        vec![0xdb, 0xff, 0xff, 0xff, 0xff, b'a'], // str32
        vec![0xdc, 0xff, 0xff, 0x00],             // array16
        vec![0x91, 0x91, 0xdd, 0xff, 0xff, 0xff, 0xff], // nested
    ] {
        let e = fast_err(&bytes, &l);
        assert!(exceeds(&e), "{e}");
    }
    let e = fast_err(&[0xdd, 0xff, 0xff, 0xff, 0xff], &l);
    assert_eq!(
        e.to_string(),
        "$: array declares 4294967295 entries but only 0 bytes are left (at byte 0)"
    );
    // 64 nested array32 headers, each claiming the rest of the input.
    let mut chain = Vec::new();
    for i in 0..64u32 {
        chain.push(0xdd);
        chain.extend_from_slice(&(5 * (63 - i) + 1).to_be_bytes());
    }
    chain.push(0xc0);
    let e = fast_err(&chain, &l);
    assert!(matches!(e.kind, DecodeErrorKind::Truncated { .. }), "{e}");

    // Element and size limits.
    let small = Limits {
        max_bytes: 1000,
        max_depth: 8,
        max_elements: 10,
    };
    let mut many = vec![0x9f];
    many.extend([0xc0; 15]);
    assert_eq!(
        fast_err(&many, &small).kind,
        DecodeErrorKind::TooManyElements { max: 10 }
    );
    let mut few = vec![0x99];
    few.extend([0xc0; 9]);
    assert!(decode(&few, &small).is_ok());
    assert_eq!(
        fast_err(&[0u8; 1001], &small).kind,
        DecodeErrorKind::TooLarge {
            len: 1001,
            max: 1000
        }
    );
}

#[test]
fn encode_errors_instead_of_garbage() {
    let two = Value::NpScalar(NdArray::from_f32(&[2], &[1.0, 2.0]).unwrap());
    assert_eq!(encode(&two), Err(EncodeError::ScalarNotOneElement(2)));
    // A one-element array of any shape is a valid scalar, as for numpy `item()`.
    let one = Value::NpScalar(NdArray::from_f32(&[1, 1], &[1.0]).unwrap());
    assert_eq!(dec(&encode(&one).unwrap()).unwrap(), scalar(1.0f32));
}

// ---------------------------------------------------------------------------------------------
// Bounded fuzzing
// ---------------------------------------------------------------------------------------------

struct SplitMix64(u64);

impl SplitMix64 {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

fn find_all(hay: &[u8], needle: &[u8]) -> Vec<usize> {
    (0..hay.len().saturating_sub(needle.len() - 1))
        .filter(|&i| hay[i..].starts_with(needle))
        .collect()
}

/// Length of the msgpack int at the start of `b` (shapes only use positive ints here).
fn int_len(b: &[u8]) -> usize {
    match b.first() {
        Some(0x00..=0x7f) => 1,
        Some(0xcc) => 2,
        Some(0xcd) => 3,
        Some(0xce) => 5,
        Some(0xcf) => 9,
        _ => 1,
    }
}

fn mutate(rng: &mut SplitMix64, seed: &[u8]) -> Vec<u8> {
    let mut b = seed.to_vec();
    for _ in 0..1 + rng.below(3) {
        if b.is_empty() {
            b.push(rng.next() as u8);
        }
        let i = rng.below(b.len());
        match rng.below(9) {
            0 => b[i] ^= 1 << rng.below(8),
            1 => b[i] = rng.next() as u8,
            2 => b.truncate(i),
            3 => {
                let n = 1 + rng.below(8);
                let ins: Vec<u8> = (0..n).map(|_| rng.next() as u8).collect();
                b.splice(i..i, ins);
            }
            4 => {
                let end = (i + 1 + rng.below(16)).min(b.len());
                b.drain(i..end);
            }
            5 => {
                // A length-bearing header with a big or off-by-a-little length.
                let markers = [0xdc, 0xdd, 0xde, 0xdf, 0xc4, 0xc5, 0xc6, 0xd9, 0xda, 0xdb];
                let m = markers[rng.below(markers.len())];
                let len = match rng.below(3) {
                    0 => u32::MAX,
                    1 => rng.next() as u32,
                    _ => (b.len() - i) as u32 + rng.below(3) as u32,
                };
                let mut h = vec![m];
                h.extend_from_slice(&len.to_be_bytes());
                b.splice(i..(i + 1).min(b.len()), h);
            }
            6 | 7 => {
                // Rewrite the shape of some ndarray.
                let at = find_all(&b, b"\xc4\x05shape");
                if at.is_empty() {
                    continue;
                }
                let start = at[rng.below(at.len())] + 7;
                let mut end = start;
                if let Some(&h) = b.get(start) {
                    end += 1;
                    if (0x90..=0x9f).contains(&h) {
                        for _ in 0..(h & 0x0f) {
                            end += int_len(b.get(end..).unwrap_or(&[]));
                        }
                    }
                }
                let dims: Vec<Value> = (0..rng.below(5))
                    .map(|_| match rng.below(6) {
                        0 => Value::Int(0),
                        1 => Value::UInt(u64::MAX),
                        2 => Value::Int(1 << 62),
                        3 => Value::Int(-(rng.below(3) as i64) - 1),
                        _ => Value::Int(rng.below(16) as i64),
                    })
                    .collect();
                let end = end.min(b.len());
                b.splice(start.min(end)..end, encode(&Value::Array(dims)).unwrap());
            }
            _ => {
                // Duplicate a range (repeats keys, grows nesting).
                let end = (i + 1 + rng.below(32)).min(b.len());
                let chunk = b[i..end].to_vec();
                b.splice(i..i, chunk);
            }
        }
    }
    b
}

#[test]
fn fuzz_decode_never_panics() {
    let mut seeds: Vec<Vec<u8>> = [OBS_HEX, RESP_HEX, BIG_HEX, EMPTY_HEX, SCALARS_HEX]
        .iter()
        .map(|h| hex(h))
        .collect();
    seeds.push(
        encode(&Value::map([
            (
                "deep",
                (0..40).fold(Value::Nil, |v, _| Value::Array(vec![v])),
            ),
            (
                "all",
                Value::Array(
                    DType::ALL
                        .iter()
                        .map(|&d| {
                            Value::NdArray(
                                NdArray::new(d, vec![2, 1], vec![1; 2 * d.itemsize()]).unwrap(),
                            )
                        })
                        .collect(),
                ),
            ),
        ]))
        .unwrap(),
    );
    let limits = [
        Limits::default(),
        Limits {
            max_bytes: 4096,
            max_depth: 8,
            max_elements: 64,
        },
    ];
    let mut rng = SplitMix64(0x5eed_f00d_0be1_u64);
    let (mut ok, mut err) = (0usize, 0usize);
    let start = Instant::now();
    let mut slowest = Duration::ZERO;
    for iter in 0..200_000 {
        let seed = &seeds[rng.below(seeds.len())];
        let input = mutate(&mut rng, seed);
        let lim = &limits[iter % 2];
        let t = Instant::now();
        let result = catch_unwind(AssertUnwindSafe(|| decode(&input, lim)));
        slowest = slowest.max(t.elapsed());
        match result {
            Err(_) => panic!("decode panicked on {input:02x?}"),
            Ok(Err(e)) => {
                err += 1;
                assert!(e.offset <= input.len(), "{e}");
            }
            Ok(Ok(v)) => {
                ok += 1;
                // Whatever decodes re-encodes to something that decodes to the same bytes.
                let again = encode(&v).unwrap();
                let v2 = decode(&again, &Limits::default()).expect("re-encoded value decodes");
                assert_eq!(encode(&v2).unwrap(), again);
            }
        }
    }
    let total = start.elapsed();
    eprintln!("fuzz: {ok} decoded, {err} rejected in {total:?}, slowest {slowest:?}");
    assert!(
        ok > 100 && err > 50_000,
        "mutations too mild or too harsh: {ok} ok, {err} err"
    );
}
