//! The numpy layer of the codec: what openpi's `msgpack_numpy` puts inside msgpack, and what
//! this crate checks about it.
//!
//! * [`DType`]: the numpy dtypes the wire may carry, `dtype.str` parsing and writing (object,
//!   void and complex refused; big-endian refused where byte order matters);
//! * [`Element`]: the Rust type of each dtype's elements;
//! * [`NdArray`]: dtype, shape and C-order bytes, always consistent (the constructor checks
//!   `data` against `shape`), with its conversions;
//! * the marker maps: [`ndarray_fields`] and [`npgeneric_fields`] rebuild an array from the
//!   fields of a map the tree walk ([`super::tree`]) found to carry `__ndarray__` or
//!   `__npgeneric__` (shape/data checks, scalar range checks), and [`write_ndarray`] /
//!   [`write_npscalar`] write them as `pack_array` does.
//!
//! Nothing here touches msgpack bytes directly: reading is the tree walk's, writing goes
//! through [`super::wire::Writer`].

use std::fmt;

pub use half::f16;

use super::wire::Writer;
use super::{DecodeErrorKind, EncodeError, Value};

/// numpy's `NPY_MAXDIMS` for numpy 1.x, which openpi-client pins (`numpy<2.0.0`).
pub const MAX_NDIM: usize = 32;

// ---------------------------------------------------------------------------------------------
// dtypes
// ---------------------------------------------------------------------------------------------

/// The numpy dtypes the wire format may carry, all stored little-endian.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DType {
    Bool,
    U8,
    I8,
    U16,
    I16,
    U32,
    I32,
    U64,
    I64,
    F16,
    F32,
    F64,
}

impl DType {
    /// Every supported dtype, in a stable order.
    pub const ALL: [DType; 12] = [
        DType::Bool,
        DType::U8,
        DType::I8,
        DType::U16,
        DType::I16,
        DType::U32,
        DType::I32,
        DType::U64,
        DType::I64,
        DType::F16,
        DType::F32,
        DType::F64,
    ];

    /// Bytes per element (numpy `dtype.itemsize`).
    pub fn itemsize(self) -> usize {
        match self {
            DType::Bool | DType::U8 | DType::I8 => 1,
            DType::U16 | DType::I16 | DType::F16 => 2,
            DType::U32 | DType::I32 | DType::F32 => 4,
            DType::U64 | DType::I64 | DType::F64 => 8,
        }
    }

    /// The string numpy's `dtype.str` gives on a little-endian machine; this is what openpi's
    /// packer writes and what [`encode`](super::encode) writes.
    pub fn numpy_str(self) -> &'static str {
        match self {
            DType::Bool => "|b1",
            DType::U8 => "|u1",
            DType::I8 => "|i1",
            DType::U16 => "<u2",
            DType::I16 => "<i2",
            DType::U32 => "<u4",
            DType::I32 => "<i4",
            DType::U64 => "<u8",
            DType::I64 => "<i8",
            DType::F16 => "<f2",
            DType::F32 => "<f4",
            DType::F64 => "<f8",
        }
    }

    /// Whether values of this dtype are floats.
    pub fn is_float(self) -> bool {
        matches!(self, DType::F16 | DType::F32 | DType::F64)
    }

    /// Parses a numpy `dtype.str`. `<`, `=` and `|` (and no prefix) mean little-endian/native,
    /// which is right on the little-endian targets this crate runs on; `>`/`!` (big-endian) are
    /// refused for multi-byte types and accepted for one-byte types, where byte order is moot.
    pub fn parse(s: &str) -> Result<DType, DTypeError> {
        let (order, body) = match s.as_bytes().first() {
            Some(b'<' | b'=' | b'|') => ('<', &s[1..]),
            Some(b'>' | b'!') => ('>', &s[1..]),
            _ => ('<', s),
        };
        let dtype = match body {
            "b1" => DType::Bool,
            "u1" => DType::U8,
            "i1" => DType::I8,
            "u2" => DType::U16,
            "i2" => DType::I16,
            "u4" => DType::U32,
            "i4" => DType::I32,
            "u8" => DType::U64,
            "i8" => DType::I64,
            "f2" => DType::F16,
            "f4" => DType::F32,
            "f8" => DType::F64,
            _ => {
                let kind = body.chars().next();
                return Err(if matches!(kind, Some('O' | 'V' | 'c')) {
                    DTypeError::Refused(s.to_string())
                } else {
                    DTypeError::Unknown(s.to_string())
                });
            }
        };
        if order == '>' && dtype.itemsize() > 1 {
            return Err(DTypeError::BigEndian(s.to_string()));
        }
        Ok(dtype)
    }
}

impl fmt::Display for DType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.numpy_str())
    }
}

/// Why a dtype string was not accepted.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum DTypeError {
    #[error("unknown or unsupported dtype {0:?}")]
    Unknown(String),
    #[error("big-endian dtype {0:?} is not supported")]
    BigEndian(String),
    #[error("dtype {0:?} is object/void/complex, which openpi refuses")]
    Refused(String),
}

// ---------------------------------------------------------------------------------------------
// elements
// ---------------------------------------------------------------------------------------------

mod sealed {
    pub trait Sealed {}
}

/// A Rust type that is the element type of one [`DType`].
pub trait Element: sealed::Sealed + Copy {
    const DTYPE: DType;
    #[doc(hidden)]
    fn put_le(self, out: &mut Vec<u8>);
    /// `bytes.len()` is exactly `DTYPE.itemsize()`.
    #[doc(hidden)]
    fn get_le(bytes: &[u8]) -> Self;
}

fn fixed<const N: usize>(bytes: &[u8]) -> [u8; N] {
    let mut a = [0u8; N];
    a.copy_from_slice(bytes);
    a
}

macro_rules! element {
    ($($t:ty => $d:ident),* $(,)?) => {$(
        impl sealed::Sealed for $t {}
        impl Element for $t {
            const DTYPE: DType = DType::$d;
            fn put_le(self, out: &mut Vec<u8>) {
                out.extend_from_slice(&self.to_le_bytes());
            }
            fn get_le(bytes: &[u8]) -> Self {
                <$t>::from_le_bytes(fixed(bytes))
            }
        }
    )*};
}

element!(u8 => U8, i8 => I8, u16 => U16, i16 => I16, u32 => U32, i32 => I32, u64 => U64,
    i64 => I64, f16 => F16, f32 => F32, f64 => F64);

impl sealed::Sealed for bool {}
impl Element for bool {
    const DTYPE: DType = DType::Bool;
    fn put_le(self, out: &mut Vec<u8>) {
        out.push(self as u8);
    }
    fn get_le(bytes: &[u8]) -> Self {
        bytes[0] != 0
    }
}

// ---------------------------------------------------------------------------------------------
// arrays
// ---------------------------------------------------------------------------------------------

/// A numpy array: dtype, shape and little-endian C-order bytes. The constructor checks that
/// `data` holds exactly `product(shape) * itemsize` bytes, so every `NdArray` is one that
/// `np.ndarray(buffer=data, dtype=dtype, shape=shape)` accepts.
#[derive(Clone, Debug, PartialEq)]
pub struct NdArray {
    dtype: DType,
    shape: Vec<usize>,
    data: Vec<u8>,
}

/// Errors from building or reading an [`NdArray`].
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum ArrayError {
    #[error("shape {shape:?} with dtype {dtype} needs {expected} bytes, data has {actual}")]
    DataLength {
        shape: Vec<usize>,
        dtype: DType,
        expected: usize,
        actual: usize,
    },
    #[error("shape {shape:?} holds {expected} elements, {actual} values were given")]
    ValueCount {
        shape: Vec<usize>,
        expected: usize,
        actual: usize,
    },
    #[error("shape {0:?} overflows the address space")]
    Overflow(Vec<usize>),
    #[error("shape {0:?} has more than {MAX_NDIM} dimensions")]
    TooManyDims(Vec<usize>),
    #[error("expected dtype {expected}, array has {found}")]
    DType { expected: DType, found: DType },
    #[error("expected shape {expected:?}, array has {found:?}")]
    Shape {
        expected: Vec<usize>,
        found: Vec<usize>,
    },
}

/// Number of elements and bytes of `shape`, or `None` on overflow.
fn shape_size(shape: &[usize], itemsize: usize) -> Option<(usize, usize)> {
    let n = shape
        .iter()
        .try_fold(1usize, |acc, &d| acc.checked_mul(d))?;
    Some((n, n.checked_mul(itemsize)?))
}

impl NdArray {
    /// Wraps raw little-endian C-order bytes, checking their length against `shape`.
    pub fn new(dtype: DType, shape: Vec<usize>, data: Vec<u8>) -> Result<Self, ArrayError> {
        if shape.len() > MAX_NDIM {
            return Err(ArrayError::TooManyDims(shape));
        }
        let (_, bytes) = shape_size(&shape, dtype.itemsize())
            .ok_or_else(|| ArrayError::Overflow(shape.clone()))?;
        if bytes != data.len() {
            return Err(ArrayError::DataLength {
                expected: bytes,
                actual: data.len(),
                shape,
                dtype,
            });
        }
        Ok(NdArray { dtype, shape, data })
    }

    /// Builds an array of `T::DTYPE` from C-order values.
    pub fn from_slice<T: Element>(shape: &[usize], values: &[T]) -> Result<Self, ArrayError> {
        if shape.len() > MAX_NDIM {
            return Err(ArrayError::TooManyDims(shape.to_vec()));
        }
        let (n, _) = shape_size(shape, T::DTYPE.itemsize())
            .ok_or_else(|| ArrayError::Overflow(shape.to_vec()))?;
        if n != values.len() {
            return Err(ArrayError::ValueCount {
                shape: shape.to_vec(),
                expected: n,
                actual: values.len(),
            });
        }
        let mut data = Vec::with_capacity(values.len() * T::DTYPE.itemsize());
        for &v in values {
            v.put_le(&mut data);
        }
        Ok(NdArray {
            dtype: T::DTYPE,
            shape: shape.to_vec(),
            data,
        })
    }

    /// A `<f4` array (state, actions).
    pub fn from_f32(shape: &[usize], values: &[f32]) -> Result<Self, ArrayError> {
        Self::from_slice(shape, values)
    }

    /// A `|u1` array (images).
    pub fn from_u8(shape: &[usize], values: &[u8]) -> Result<Self, ArrayError> {
        Self::from_slice(shape, values)
    }

    /// A zero-dimensional array holding one value (numpy shape `()`); wrapped in
    /// [`Value::NpScalar`] it is an `np.generic` on the wire.
    pub fn scalar<T: Element>(value: T) -> Self {
        let mut data = Vec::with_capacity(T::DTYPE.itemsize());
        value.put_le(&mut data);
        NdArray {
            dtype: T::DTYPE,
            shape: Vec::new(),
            data,
        }
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    pub fn ndim(&self) -> usize {
        self.shape.len()
    }

    /// Number of elements (`size` in numpy).
    pub fn len(&self) -> usize {
        self.data.len() / self.dtype.itemsize()
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// The raw little-endian C-order bytes.
    pub fn data(&self) -> &[u8] {
        &self.data
    }

    pub fn into_data(self) -> Vec<u8> {
        self.data
    }

    /// Errors unless the dtype is `dtype`.
    pub fn expect_dtype(&self, dtype: DType) -> Result<&Self, ArrayError> {
        if self.dtype == dtype {
            Ok(self)
        } else {
            Err(ArrayError::DType {
                expected: dtype,
                found: self.dtype,
            })
        }
    }

    /// Errors unless the shape is exactly `shape`.
    pub fn expect_shape(&self, shape: &[usize]) -> Result<&Self, ArrayError> {
        if self.shape == shape {
            Ok(self)
        } else {
            Err(ArrayError::Shape {
                expected: shape.to_vec(),
                found: self.shape.clone(),
            })
        }
    }

    /// The elements as `T`; the dtype must be exactly `T::DTYPE` (no conversion).
    pub fn to_vec<T: Element>(&self) -> Result<Vec<T>, ArrayError> {
        self.expect_dtype(T::DTYPE)?;
        Ok(self.elements().map(T::get_le).collect())
    }

    /// The bytes of a `|u1` array.
    pub fn as_u8(&self) -> Result<&[u8], ArrayError> {
        self.expect_dtype(DType::U8)?;
        Ok(&self.data)
    }

    fn elements(&self) -> std::slice::ChunksExact<'_, u8> {
        self.data.chunks_exact(self.dtype.itemsize())
    }

    /// Converts every element of any dtype to `f64` (bool is 0/1; 64-bit integers above 2^53
    /// round).
    pub fn to_f64_vec(&self) -> Vec<f64> {
        let d = self.dtype;
        self.elements().map(|b| element_f64(d, b)).collect()
    }

    /// Converts every element of any dtype to `f32`, as numpy's `astype(np.float32)` does
    /// (integers and `<f8` round to nearest).
    pub fn to_f32_vec(&self) -> Vec<f32> {
        let d = self.dtype;
        self.elements()
            .map(|b| match d {
                DType::F32 => f32::get_le(b),
                DType::F16 => f16::get_le(b).to_f32(),
                DType::I64 => i64::get_le(b) as f32,
                DType::U64 => u64::get_le(b) as f32,
                _ => element_f64(d, b) as f32,
            })
            .collect()
    }
}

fn element_f64(d: DType, b: &[u8]) -> f64 {
    match d {
        DType::Bool => bool::get_le(b) as u8 as f64,
        DType::U8 => b[0] as f64,
        DType::I8 => i8::get_le(b) as f64,
        DType::U16 => u16::get_le(b) as f64,
        DType::I16 => i16::get_le(b) as f64,
        DType::U32 => u32::get_le(b) as f64,
        DType::I32 => i32::get_le(b) as f64,
        DType::U64 => u64::get_le(b) as f64,
        DType::I64 => i64::get_le(b) as f64,
        DType::F16 => f16::get_le(b).to_f64(),
        DType::F32 => f32::get_le(b) as f64,
        DType::F64 => f64::get_le(b),
    }
}

// ---------------------------------------------------------------------------------------------
// marker maps
// ---------------------------------------------------------------------------------------------

/// The bin key whose presence makes a map an `np.ndarray` (`unpack_array` tests it first).
pub(super) const NDARRAY_KEY: &[u8] = b"__ndarray__";
/// The bin key whose presence makes a map an `np.generic` scalar.
pub(super) const NPGENERIC_KEY: &[u8] = b"__npgeneric__";

/// Why a marker map is not an array. `field` names the field at fault (`None`: the map itself,
/// as for a missing field); the tree walk reports the error at the map's path, plus `.field`.
#[derive(Debug)]
pub(super) struct FieldError {
    pub field: Option<&'static str>,
    pub kind: DecodeErrorKind,
}

impl FieldError {
    fn at(field: &'static str, kind: DecodeErrorKind) -> Self {
        FieldError {
            field: Some(field),
            kind,
        }
    }
}

/// The bin-keyed field `name`, taken out of the marker map by `fields`.
fn required(
    fields: &mut impl FnMut(&'static str) -> Option<Value>,
    name: &'static str,
) -> Result<Value, FieldError> {
    fields(name).ok_or(FieldError {
        field: None,
        kind: DecodeErrorKind::MissingField(name),
    })
}

fn dtype_field(
    fields: &mut impl FnMut(&'static str) -> Option<Value>,
) -> Result<DType, FieldError> {
    let v = required(fields, "dtype")?;
    // openpi sends `dtype.str` as str; `np.dtype` would take bytes too.
    let parsed = match &v {
        Value::String(s) => DType::parse(s),
        Value::Binary(b) => DType::parse(&String::from_utf8_lossy(b)),
        other => {
            let kind = DecodeErrorKind::FieldType {
                expected: "a dtype string",
                found: other.type_name(),
            };
            return Err(FieldError::at("dtype", kind));
        }
    };
    parsed.map_err(|e| FieldError::at("dtype", e.into()))
}

/// `np.ndarray(buffer=data, dtype=np.dtype(dtype), shape=shape)` from the fields of an
/// `__ndarray__` map (`fields(name)` removes and returns one), in upstream's order: dtype, data,
/// shape. Stricter than numpy: `data` must be exactly as long as `shape` needs.
pub(super) fn ndarray_fields(
    mut fields: impl FnMut(&'static str) -> Option<Value>,
) -> Result<NdArray, FieldError> {
    let dtype = dtype_field(&mut fields)?;
    let data = match required(&mut fields, "data")? {
        Value::Binary(b) => b,
        other => {
            let kind = DecodeErrorKind::FieldType {
                expected: "bin data",
                found: other.type_name(),
            };
            return Err(FieldError::at("data", kind));
        }
    };
    let dims = match required(&mut fields, "shape")? {
        Value::Array(items) => items,
        other => {
            let kind = DecodeErrorKind::FieldType {
                expected: "an array of ints",
                found: other.type_name(),
            };
            return Err(FieldError::at("shape", kind));
        }
    };
    let shape = checked_shape(dtype, &dims, data.len()).map_err(|k| FieldError::at("shape", k))?;
    Ok(NdArray { dtype, shape, data })
}

/// The dimensions of a decoded `shape`, checked: at most [`MAX_NDIM`] non-negative ints whose
/// product times the itemsize is exactly `data_len`.
fn checked_shape(
    dtype: DType,
    dims: &[Value],
    data_len: usize,
) -> Result<Vec<usize>, DecodeErrorKind> {
    if dims.len() > MAX_NDIM {
        return Err(DecodeErrorKind::TooManyDims(dims.len()));
    }
    let mut shape64 = Vec::with_capacity(dims.len());
    for d in dims {
        match *d {
            Value::Int(i) if i >= 0 => shape64.push(i as u64),
            Value::UInt(u) => shape64.push(u),
            Value::Int(i) => return Err(DecodeErrorKind::NegativeDim(i)),
            ref other => {
                return Err(DecodeErrorKind::FieldType {
                    expected: "an int dimension",
                    found: other.type_name(),
                })
            }
        }
    }
    let bytes = shape64
        .iter()
        .try_fold(dtype.itemsize() as u64, |acc, &d| acc.checked_mul(d))
        .and_then(|b| usize::try_from(b).ok());
    let Some(expected) = bytes else {
        return Err(DecodeErrorKind::ShapeOverflow {
            shape: shape64,
            dtype,
        });
    };
    if expected != data_len {
        return Err(DecodeErrorKind::ShapeMismatch {
            shape: shape64,
            dtype,
            expected,
            actual: data_len,
        });
    }
    // Every dimension is <= expected bytes here, so none overflows usize.
    Ok(shape64.into_iter().map(|d| d as usize).collect())
}

/// `np.dtype(dtype).type(data)` from the fields of an `__npgeneric__` map, where `data` is the
/// `obj.item()` Python value (bool, int or float); integers that do not fit the dtype are
/// refused.
pub(super) fn npgeneric_fields(
    mut fields: impl FnMut(&'static str) -> Option<Value>,
) -> Result<NdArray, FieldError> {
    let dtype = dtype_field(&mut fields)?;
    let v = required(&mut fields, "data")?;
    let out_of_range = |v: &Value| DecodeErrorKind::ScalarOutOfRange {
        value: match v {
            Value::Int(i) => i.to_string(),
            Value::UInt(u) => u.to_string(),
            other => format!("{other:?}"),
        },
        dtype,
    };
    macro_rules! int {
        ($t:ty) => {{
            let r = match v {
                Value::Bool(b) => Ok(NdArray::scalar(b as $t)),
                Value::Int(i) => <$t>::try_from(i).map(NdArray::scalar).map_err(|_| ()),
                Value::UInt(u) => <$t>::try_from(u).map(NdArray::scalar).map_err(|_| ()),
                _ => Err(()),
            };
            match r {
                Ok(a) => Ok(a),
                Err(()) if matches!(v, Value::Int(_) | Value::UInt(_)) => Err(out_of_range(&v)),
                Err(()) => Err(DecodeErrorKind::FieldType {
                    expected: "an int scalar",
                    found: v.type_name(),
                }),
            }
        }};
    }
    let number = match v {
        Value::Bool(b) => Some(b as u8 as f64),
        Value::Int(i) => Some(i as f64),
        Value::UInt(u) => Some(u as f64),
        Value::Float(f) => Some(f),
        _ => None,
    };
    let float_err = || DecodeErrorKind::FieldType {
        expected: "a number",
        found: v.type_name(),
    };
    let result = match dtype {
        DType::Bool => match number {
            Some(x) => Ok(NdArray::scalar(x != 0.0)),
            None => Err(float_err()),
        },
        DType::U8 => int!(u8),
        DType::I8 => int!(i8),
        DType::U16 => int!(u16),
        DType::I16 => int!(i16),
        DType::U32 => int!(u32),
        DType::I32 => int!(i32),
        DType::U64 => int!(u64),
        DType::I64 => int!(i64),
        DType::F16 => number
            .map(|x| NdArray::scalar(f16::from_f64(x)))
            .ok_or_else(float_err),
        DType::F32 => number
            .map(|x| NdArray::scalar(x as f32))
            .ok_or_else(float_err),
        DType::F64 => number.map(NdArray::scalar).ok_or_else(float_err),
    };
    result.map_err(|kind| FieldError::at("data", kind))
}

/// An `np.ndarray` as `pack_array` writes it: bin keys, bin data, str dtype, int array shape.
pub(super) fn write_ndarray(w: &mut Writer, a: &NdArray) -> Result<(), EncodeError> {
    w.map_len(4)?;
    w.bin(NDARRAY_KEY)?;
    w.bool(true);
    w.bin(b"data")?;
    w.bin(&a.data)?;
    w.bin(b"dtype")?;
    w.str(a.dtype.numpy_str())?;
    w.bin(b"shape")?;
    w.array_len(a.shape.len())?;
    for &d in &a.shape {
        w.uint(d as u64);
    }
    Ok(())
}

/// An `np.generic` scalar as `pack_array` writes it: `obj.item()`, a Python bool, int or float
/// (always float64), under bin keys. `np.float64` subclasses Python `float`, so msgpack packs it
/// natively and never calls `pack_array`: it goes out as a plain float64.
pub(super) fn write_npscalar(w: &mut Writer, a: &NdArray) -> Result<(), EncodeError> {
    let mut elems = a.elements();
    let (Some(b), None) = (elems.next(), elems.next()) else {
        return Err(EncodeError::ScalarNotOneElement(a.len()));
    };
    if a.dtype == DType::F64 {
        w.f64(f64::get_le(b));
        return Ok(());
    }
    w.map_len(3)?;
    w.bin(NPGENERIC_KEY)?;
    w.bool(true);
    w.bin(b"data")?;
    match a.dtype {
        DType::Bool => w.bool(bool::get_le(b)),
        DType::U8 | DType::U16 | DType::U32 | DType::U64 => {
            let mut le = [0u8; 8];
            le[..b.len()].copy_from_slice(b);
            w.uint(u64::from_le_bytes(le));
        }
        DType::I8 => w.int(i8::get_le(b) as i64),
        DType::I16 => w.int(i16::get_le(b) as i64),
        DType::I32 => w.int(i32::get_le(b) as i64),
        DType::I64 => w.int(i64::get_le(b)),
        DType::F16 | DType::F32 | DType::F64 => w.f64(element_f64(a.dtype, b)),
    }
    w.bin(b"dtype")?;
    w.str(a.dtype.numpy_str())?;
    Ok(())
}
