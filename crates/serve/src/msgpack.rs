//! msgpack codec compatible with openpi's `msgpack_numpy` (openpi-client 0.1.2,
//! `packages/openpi-client/src/openpi_client/msgpack_numpy.py`).
//!
//! What upstream does, and therefore what this module reproduces:
//!
//! * `packb`/`Packer` are `msgpack.packb`/`msgpack.Packer` (msgpack-python >= 1.0, so
//!   `use_bin_type=True`: `str` becomes msgpack str, `bytes` becomes msgpack bin, floats are
//!   float64, integers use the smallest encoding) with a `default` hook that turns
//!   * an `np.ndarray` into the map `{b"__ndarray__": True, b"data": obj.tobytes(),
//!     b"dtype": obj.dtype.str, b"shape": obj.shape}`: the four keys are *bin*, `data` is bin
//!     (C-order bytes), `dtype` is a *str* such as `"<f4"`, `shape` is an array of ints;
//!   * an `np.generic` scalar into `{b"__npgeneric__": True, b"data": obj.item(),
//!     b"dtype": obj.dtype.str}`: `data` is the *Python value* (bool, int or float), not bytes
//!     (`np.float64` never gets here: it subclasses `float` and is packed as a plain float64);
//!   * and refuses dtype kinds `V`, `O` and `c` (void, object, complex).
//! * `unpackb` is `msgpack.unpackb` (`raw=False`, `strict_map_key=True`: map keys must be str or
//!   bin) with an `object_hook` that tests for the *presence* of the bin key `__ndarray__`
//!   (then `__npgeneric__`) in every decoded map and rebuilds the array with
//!   `np.ndarray(buffer=data, dtype=np.dtype(dtype), shape=shape)`. Maps whose markers are str
//!   keys are left as plain dicts. The hook does not refuse object dtypes, so a hostile peer can
//!   make upstream read raw bytes as `PyObject` pointers; this decoder refuses them.
//!
//! Where this decoder is stricter than upstream (deliberately, because it faces the network):
//! data longer than `shape` needs is refused (numpy accepts a larger buffer), integer scalars
//! that do not fit their dtype are refused (numpy 1.x wraps them), duplicate map keys are
//! refused (Python keeps the last), non-string keys of plain maps are refused (the [`Value`]
//! tree has string keys only), and msgpack ext types are refused.

use std::fmt;

pub use half::f16;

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
    /// packer writes and what [`encode`] writes.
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
// values
// ---------------------------------------------------------------------------------------------

/// A decoded message. Positive integers that fit `i64` decode as [`Value::Int`]; only larger
/// ones are [`Value::UInt`]. Maps keep wire order.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    Nil,
    Bool(bool),
    Int(i64),
    UInt(u64),
    Float(f64),
    String(String),
    Binary(Vec<u8>),
    Array(Vec<Value>),
    Map(Vec<(String, Value)>),
    /// `np.ndarray`.
    NdArray(NdArray),
    /// `np.generic` scalar (e.g. `np.float32(1.0)`): an [`NdArray`] with exactly one element,
    /// normally of shape `[]` (see [`NdArray::scalar`]). A `<f8` scalar encodes as a plain
    /// float, as `np.float64` does upstream, and so decodes as [`Value::Float`].
    NpScalar(NdArray),
}

/// Errors from the typed accessors of [`Value`].
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum AccessError {
    #[error("expected {expected}, found {found}")]
    Type {
        expected: &'static str,
        found: &'static str,
    },
    #[error("missing key {key:?} (keys present: {present:?})")]
    MissingKey { key: String, present: Vec<String> },
}

impl Value {
    /// What kind of value this is, for messages.
    pub fn type_name(&self) -> &'static str {
        match self {
            Value::Nil => "nil",
            Value::Bool(_) => "bool",
            Value::Int(_) | Value::UInt(_) => "int",
            Value::Float(_) => "float",
            Value::String(_) => "string",
            Value::Binary(_) => "binary",
            Value::Array(_) => "array",
            Value::Map(_) => "map",
            Value::NdArray(_) => "ndarray",
            Value::NpScalar(_) => "numpy scalar",
        }
    }

    /// Builds a map from `(key, value)` pairs.
    pub fn map<K: Into<String>>(entries: impl IntoIterator<Item = (K, Value)>) -> Value {
        Value::Map(entries.into_iter().map(|(k, v)| (k.into(), v)).collect())
    }

    /// The entry `key` of a map (first match), `None` for a non-map or a missing key.
    pub fn get(&self, key: &str) -> Option<&Value> {
        self.as_map()?
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v)
    }

    pub fn as_map(&self) -> Option<&[(String, Value)]> {
        match self {
            Value::Map(m) => Some(m),
            _ => None,
        }
    }

    pub fn as_array(&self) -> Option<&[Value]> {
        match self {
            Value::Array(a) => Some(a),
            _ => None,
        }
    }

    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::String(s) => Some(s),
            _ => None,
        }
    }

    pub fn as_bool(&self) -> Option<bool> {
        match self {
            Value::Bool(b) => Some(*b),
            _ => None,
        }
    }

    /// An integer that fits `i64`.
    pub fn as_i64(&self) -> Option<i64> {
        match self {
            Value::Int(i) => Some(*i),
            Value::UInt(u) => i64::try_from(*u).ok(),
            _ => None,
        }
    }

    /// A float, or an integer converted to `f64` (Python peers send `1` for `1.0`).
    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Value::Float(f) => Some(*f),
            Value::Int(i) => Some(*i as f64),
            Value::UInt(u) => Some(*u as f64),
            _ => None,
        }
    }

    pub fn as_ndarray(&self) -> Option<&NdArray> {
        match self {
            Value::NdArray(a) => Some(a),
            _ => None,
        }
    }

    /// Like [`Value::get`], with an error naming the missing key and the keys present.
    pub fn try_get(&self, key: &str) -> Result<&Value, AccessError> {
        let map = self.as_map().ok_or(AccessError::Type {
            expected: "map",
            found: self.type_name(),
        })?;
        map.iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v)
            .ok_or_else(|| AccessError::MissingKey {
                key: key.to_string(),
                present: map.iter().map(|(k, _)| k.clone()).collect(),
            })
    }

    /// Like [`Value::as_ndarray`], with an error naming what was found instead.
    pub fn try_ndarray(&self) -> Result<&NdArray, AccessError> {
        self.as_ndarray().ok_or(AccessError::Type {
            expected: "ndarray",
            found: self.type_name(),
        })
    }

    /// Like [`Value::as_str`], with an error naming what was found instead.
    pub fn try_str(&self) -> Result<&str, AccessError> {
        self.as_str().ok_or(AccessError::Type {
            expected: "string",
            found: self.type_name(),
        })
    }
}

impl From<NdArray> for Value {
    fn from(a: NdArray) -> Self {
        Value::NdArray(a)
    }
}

// ---------------------------------------------------------------------------------------------
// encoding
// ---------------------------------------------------------------------------------------------

/// Why a value cannot be encoded.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    #[error("{what} of length {len} exceeds msgpack's 2^32-1 limit")]
    TooLong { what: &'static str, len: usize },
    #[error("numpy scalar must hold exactly one element, has {0}")]
    ScalarNotOneElement(usize),
}

/// Encodes `value` byte-for-byte as openpi's `msgpack_numpy.packb` encodes the corresponding
/// Python object (`dict` with `str` keys, `list`, `np.ndarray`, `np.generic`, ...), so that
/// `msgpack_numpy.unpackb` yields numpy arrays.
///
/// # Panics
/// If [`try_encode`] fails: a string, binary, array or map longer than `u32::MAX`, or a
/// [`Value::NpScalar`] that does not hold exactly one element.
pub fn encode(value: &Value) -> Vec<u8> {
    match try_encode(value) {
        Ok(v) => v,
        Err(e) => panic!("msgpack encode: {e}"),
    }
}

/// [`encode`] without the panics.
pub fn try_encode(value: &Value) -> Result<Vec<u8>, EncodeError> {
    let mut out = Vec::new();
    write_value(&mut out, value)?;
    Ok(out)
}

fn len32(what: &'static str, len: usize) -> Result<u32, EncodeError> {
    u32::try_from(len).map_err(|_| EncodeError::TooLong { what, len })
}

fn write_uint(out: &mut Vec<u8>, v: u64) {
    if v < 0x80 {
        out.push(v as u8);
    } else if v <= u8::MAX as u64 {
        out.extend_from_slice(&[0xcc, v as u8]);
    } else if v <= u16::MAX as u64 {
        out.push(0xcd);
        out.extend_from_slice(&(v as u16).to_be_bytes());
    } else if v <= u32::MAX as u64 {
        out.push(0xce);
        out.extend_from_slice(&(v as u32).to_be_bytes());
    } else {
        out.push(0xcf);
        out.extend_from_slice(&v.to_be_bytes());
    }
}

/// msgpack-python packs non-negative ints as unsigned and negative ones in the smallest
/// signed format.
fn write_int(out: &mut Vec<u8>, v: i64) {
    if v >= 0 {
        write_uint(out, v as u64);
    } else if v >= -32 {
        out.push(v as u8);
    } else if v >= i8::MIN as i64 {
        out.extend_from_slice(&[0xd0, v as u8]);
    } else if v >= i16::MIN as i64 {
        out.push(0xd1);
        out.extend_from_slice(&(v as i16).to_be_bytes());
    } else if v >= i32::MIN as i64 {
        out.push(0xd2);
        out.extend_from_slice(&(v as i32).to_be_bytes());
    } else {
        out.push(0xd3);
        out.extend_from_slice(&v.to_be_bytes());
    }
}

fn write_f64(out: &mut Vec<u8>, v: f64) {
    out.push(0xcb);
    out.extend_from_slice(&v.to_be_bytes());
}

/// A header with a fix form (`fix_base | len` for `len <= fix_max`) and 16/32-bit forms;
/// `m8` is the 8-bit form where one exists (str8 and bin8).
fn write_header(out: &mut Vec<u8>, len: u32, fix: Option<(u8, u32)>, m8: Option<u8>, m16: u8) {
    match (fix, m8) {
        (Some((base, max)), _) if len <= max => out.push(base | len as u8),
        (_, Some(m)) if len <= u8::MAX as u32 => out.extend_from_slice(&[m, len as u8]),
        _ if len <= u16::MAX as u32 => {
            out.push(m16);
            out.extend_from_slice(&(len as u16).to_be_bytes());
        }
        _ => {
            out.push(m16 + 1);
            out.extend_from_slice(&len.to_be_bytes());
        }
    }
}

fn write_str(out: &mut Vec<u8>, s: &str) -> Result<(), EncodeError> {
    write_header(
        out,
        len32("string", s.len())?,
        Some((0xa0, 31)),
        Some(0xd9),
        0xda,
    );
    out.extend_from_slice(s.as_bytes());
    Ok(())
}

fn write_bin(out: &mut Vec<u8>, b: &[u8]) -> Result<(), EncodeError> {
    write_header(out, len32("binary", b.len())?, None, Some(0xc4), 0xc5);
    out.extend_from_slice(b);
    Ok(())
}

fn write_array_header(out: &mut Vec<u8>, len: usize) -> Result<(), EncodeError> {
    write_header(out, len32("array", len)?, Some((0x90, 15)), None, 0xdc);
    Ok(())
}

fn write_map_header(out: &mut Vec<u8>, len: usize) -> Result<(), EncodeError> {
    write_header(out, len32("map", len)?, Some((0x80, 15)), None, 0xde);
    Ok(())
}

fn write_value(out: &mut Vec<u8>, value: &Value) -> Result<(), EncodeError> {
    match value {
        Value::Nil => out.push(0xc0),
        Value::Bool(b) => out.push(if *b { 0xc3 } else { 0xc2 }),
        Value::Int(i) => write_int(out, *i),
        Value::UInt(u) => write_uint(out, *u),
        Value::Float(f) => write_f64(out, *f),
        Value::String(s) => write_str(out, s)?,
        Value::Binary(b) => write_bin(out, b)?,
        Value::Array(items) => {
            write_array_header(out, items.len())?;
            for item in items {
                write_value(out, item)?;
            }
        }
        Value::Map(entries) => {
            write_map_header(out, entries.len())?;
            for (k, v) in entries {
                write_str(out, k)?;
                write_value(out, v)?;
            }
        }
        Value::NdArray(a) => {
            // Key order and types as in `pack_array`: bin keys, bin data, str dtype, int array.
            write_map_header(out, 4)?;
            write_bin(out, NDARRAY_KEY)?;
            out.push(0xc3);
            write_bin(out, b"data")?;
            write_bin(out, &a.data)?;
            write_bin(out, b"dtype")?;
            write_str(out, a.dtype.numpy_str())?;
            write_bin(out, b"shape")?;
            write_array_header(out, a.shape.len())?;
            for &d in &a.shape {
                write_uint(out, d as u64);
            }
        }
        Value::NpScalar(a) => {
            // `pack_array` sends `obj.item()`: a Python bool, int or float (always float64).
            let mut elems = a.elements();
            let (Some(b), None) = (elems.next(), elems.next()) else {
                return Err(EncodeError::ScalarNotOneElement(a.len()));
            };
            // `np.float64` subclasses Python `float`, so msgpack packs it natively and never
            // calls `pack_array`: it arrives as a plain float64.
            if a.dtype == DType::F64 {
                write_f64(out, f64::get_le(b));
                return Ok(());
            }
            write_map_header(out, 3)?;
            write_bin(out, NPGENERIC_KEY)?;
            out.push(0xc3);
            write_bin(out, b"data")?;
            match a.dtype {
                DType::Bool => out.push(if b[0] != 0 { 0xc3 } else { 0xc2 }),
                DType::U8 | DType::U16 | DType::U32 | DType::U64 => {
                    let mut le = [0u8; 8];
                    le[..b.len()].copy_from_slice(b);
                    write_uint(out, u64::from_le_bytes(le));
                }
                DType::I8 => write_int(out, i8::get_le(b) as i64),
                DType::I16 => write_int(out, i16::get_le(b) as i64),
                DType::I32 => write_int(out, i32::get_le(b) as i64),
                DType::I64 => write_int(out, i64::get_le(b)),
                DType::F16 | DType::F32 | DType::F64 => write_f64(out, element_f64(a.dtype, b)),
            }
            write_bin(out, b"dtype")?;
            write_str(out, a.dtype.numpy_str())?;
        }
    }
    Ok(())
}

const NDARRAY_KEY: &[u8] = b"__ndarray__";
const NPGENERIC_KEY: &[u8] = b"__npgeneric__";

// ---------------------------------------------------------------------------------------------
// decoding
// ---------------------------------------------------------------------------------------------

/// Bounds on what [`decode`] accepts. Memory use is at most about the input size plus
/// `max_elements` times `size_of::<Value>()`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Limits {
    /// Largest accepted message, in bytes.
    pub max_bytes: usize,
    /// Deepest accepted nesting of arrays and maps (a flat map is depth 1).
    pub max_depth: usize,
    /// Most msgpack values (every array item, map key and map value counts; the bytes of an
    /// ndarray count as one) in one message.
    pub max_elements: usize,
}

impl Default for Limits {
    /// 64 MiB, depth 64, one million values: far above an openpi observation (a few camera
    /// images as ndarrays plus a handful of keys) and small enough to be safe.
    fn default() -> Self {
        Limits {
            max_bytes: 64 << 20,
            max_depth: 64,
            max_elements: 1_000_000,
        }
    }
}

/// A decoding failure: what went wrong, where in the value tree (`$` is the root, e.g.
/// `$.observation/image.shape[2]`), and at which byte offset of the input.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{path}: {kind} (at byte {offset})")]
pub struct DecodeError {
    pub path: String,
    pub offset: usize,
    pub kind: DecodeErrorKind,
}

/// The kinds of [`DecodeError`].
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum DecodeErrorKind {
    #[error("message is {len} bytes, more than the limit of {max}")]
    TooLarge { len: usize, max: usize },
    #[error("input ends early: needed {needed} more bytes, {available} left")]
    Truncated { needed: u64, available: usize },
    #[error("{count} bytes left over after the message")]
    TrailingBytes { count: usize },
    #[error("nesting deeper than the limit of {max}")]
    TooDeep { max: usize },
    #[error("more than the limit of {max} values")]
    TooManyElements { max: usize },
    #[error("{what} declares {declared} entries but only {remaining} bytes are left")]
    LengthExceedsInput {
        what: &'static str,
        declared: u64,
        remaining: usize,
    },
    #[error("reserved msgpack byte 0xc1")]
    ReservedMarker,
    #[error("msgpack ext type {0} is not supported")]
    UnsupportedExt(i8),
    #[error("string is not valid UTF-8")]
    InvalidUtf8,
    #[error("map keys must be strings, found {0}")]
    NonStringKey(String),
    #[error("duplicate map key {0}")]
    DuplicateKey(String),
    #[error("ndarray/npgeneric map lacks the bin key {0:?}")]
    MissingField(&'static str),
    #[error("expected {expected}, found {found}")]
    FieldType {
        expected: &'static str,
        found: &'static str,
    },
    #[error(transparent)]
    DType(#[from] DTypeError),
    #[error("shape has {0} dimensions, more than numpy's {MAX_NDIM}")]
    TooManyDims(usize),
    #[error("shape dimension {0} is negative")]
    NegativeDim(i64),
    #[error("shape {shape:?} with dtype {dtype} overflows")]
    ShapeOverflow { shape: Vec<u64>, dtype: DType },
    #[error("shape {shape:?} with dtype {dtype} needs {expected} bytes, data has {actual}")]
    ShapeMismatch {
        shape: Vec<u64>,
        dtype: DType,
        expected: usize,
        actual: usize,
    },
    #[error("scalar {value} does not fit dtype {dtype}")]
    ScalarOutOfRange { value: String, dtype: DType },
}

/// Decodes one openpi message. Never panics; refuses input over `limits`, and allocates no
/// more than the input justifies: every declared length is checked against the bytes left
/// before anything is reserved, and an ndarray's `shape` must describe its `data` exactly.
pub fn decode(bytes: &[u8], limits: &Limits) -> Result<Value, DecodeError> {
    let mut d = Decoder {
        input: bytes,
        pos: 0,
        limits,
        elements: 0,
        path: Vec::new(),
    };
    if bytes.len() > limits.max_bytes {
        return Err(d.err_at(
            0,
            DecodeErrorKind::TooLarge {
                len: bytes.len(),
                max: limits.max_bytes,
            },
        ));
    }
    let value = d.value(0)?;
    if d.pos != bytes.len() {
        let count = bytes.len() - d.pos;
        return Err(d.err_at(d.pos, DecodeErrorKind::TrailingBytes { count }));
    }
    Ok(value)
}

#[derive(Clone, Copy)]
enum Seg {
    /// A map key: byte range in the input, and whether it was bin.
    Key(usize, usize, bool),
    Index(usize),
    Field(&'static str),
}

/// A map key still pointing into the input.
#[derive(Clone, Copy)]
struct RawKey {
    start: usize,
    end: usize,
    bin: bool,
    offset: usize,
}

struct Decoder<'a> {
    input: &'a [u8],
    pos: usize,
    limits: &'a Limits,
    elements: usize,
    path: Vec<Seg>,
}

fn write_key(out: &mut String, key: &[u8], bin: bool) {
    let text = String::from_utf8_lossy(key);
    let plain = !text.is_empty()
        && text
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '/'));
    if bin {
        out.push_str(&format!("[b{text:?}]"));
    } else if plain {
        out.push('.');
        out.push_str(&text);
    } else {
        out.push_str(&format!("[{text:?}]"));
    }
}

impl<'a> Decoder<'a> {
    fn path_string(&self) -> String {
        let mut s = String::from("$");
        for seg in &self.path {
            match *seg {
                Seg::Key(a, b, bin) => write_key(&mut s, &self.input[a..b], bin),
                Seg::Index(i) => s.push_str(&format!("[{i}]")),
                Seg::Field(f) => {
                    s.push('.');
                    s.push_str(f);
                }
            }
        }
        s
    }

    fn err_at(&self, offset: usize, kind: DecodeErrorKind) -> DecodeError {
        DecodeError {
            path: self.path_string(),
            offset,
            kind,
        }
    }

    fn remaining(&self) -> usize {
        self.input.len() - self.pos
    }

    fn take(&mut self, n: u64) -> Result<&'a [u8], DecodeError> {
        let available = self.remaining();
        if n > available as u64 {
            return Err(self.err_at(
                self.pos,
                DecodeErrorKind::Truncated {
                    needed: n,
                    available,
                },
            ));
        }
        let start = self.pos;
        self.pos += n as usize;
        Ok(&self.input[start..self.pos])
    }

    fn u8(&mut self) -> Result<u8, DecodeError> {
        Ok(self.take(1)?[0])
    }

    fn be<const N: usize>(&mut self) -> Result<[u8; N], DecodeError> {
        Ok(fixed(self.take(N as u64)?))
    }

    fn u16(&mut self) -> Result<u64, DecodeError> {
        Ok(u16::from_be_bytes(self.be()?) as u64)
    }

    fn u32(&mut self) -> Result<u64, DecodeError> {
        Ok(u32::from_be_bytes(self.be()?) as u64)
    }

    fn count(&mut self, n: u64, offset: usize) -> Result<(), DecodeError> {
        let max = self.limits.max_elements;
        match (self.elements as u64).checked_add(n) {
            Some(total) if total <= max as u64 => {
                self.elements = total as usize;
                Ok(())
            }
            _ => Err(self.err_at(offset, DecodeErrorKind::TooManyElements { max })),
        }
    }

    /// Refuses a container header before anything is reserved for it.
    fn check_container(
        &mut self,
        what: &'static str,
        n: u64,
        min_bytes_each: u64,
        depth: usize,
        offset: usize,
    ) -> Result<(), DecodeError> {
        if depth >= self.limits.max_depth {
            let max = self.limits.max_depth;
            return Err(self.err_at(offset, DecodeErrorKind::TooDeep { max }));
        }
        let remaining = self.remaining();
        if n.saturating_mul(min_bytes_each) > remaining as u64 {
            return Err(self.err_at(
                offset,
                DecodeErrorKind::LengthExceedsInput {
                    what,
                    declared: n,
                    remaining,
                },
            ));
        }
        // Keys and values are counted as they are read; this only fails fast.
        let max = self.limits.max_elements;
        if (self.elements as u64).saturating_add(n.saturating_mul(min_bytes_each)) > max as u64 {
            return Err(self.err_at(offset, DecodeErrorKind::TooManyElements { max }));
        }
        Ok(())
    }

    fn value(&mut self, depth: usize) -> Result<Value, DecodeError> {
        let offset = self.pos;
        self.count(1, offset)?;
        let m = self.u8()?;
        Ok(match m {
            0x00..=0x7f => Value::Int(m as i64),
            0x80..=0x8f => return self.map((m & 0x0f) as u64, depth, offset),
            0x90..=0x9f => return self.array((m & 0x0f) as u64, depth, offset),
            0xa0..=0xbf => Value::String(self.str_body((m & 0x1f) as u64)?),
            0xc0 => Value::Nil,
            0xc1 => return Err(self.err_at(offset, DecodeErrorKind::ReservedMarker)),
            0xc2 => Value::Bool(false),
            0xc3 => Value::Bool(true),
            0xc4 => {
                let n = self.u8()? as u64;
                Value::Binary(self.take(n)?.to_vec())
            }
            0xc5 => {
                let n = self.u16()?;
                Value::Binary(self.take(n)?.to_vec())
            }
            0xc6 => {
                let n = self.u32()?;
                Value::Binary(self.take(n)?.to_vec())
            }
            0xc7..=0xc9 | 0xd4..=0xd8 => {
                let len_bytes = match m {
                    0xc7 => 1,
                    0xc8 => 2,
                    0xc9 => 4,
                    _ => 0,
                };
                self.take(len_bytes)?;
                let ty = self.u8()? as i8;
                return Err(self.err_at(offset, DecodeErrorKind::UnsupportedExt(ty)));
            }
            0xca => Value::Float(f32::from_be_bytes(self.be()?) as f64),
            0xcb => Value::Float(f64::from_be_bytes(self.be()?)),
            0xcc => Value::Int(self.u8()? as i64),
            0xcd => Value::Int(self.u16()? as i64),
            0xce => Value::Int(self.u32()? as i64),
            0xcf => {
                let u = u64::from_be_bytes(self.be()?);
                match i64::try_from(u) {
                    Ok(i) => Value::Int(i),
                    Err(_) => Value::UInt(u),
                }
            }
            0xd0 => Value::Int(self.u8()? as i8 as i64),
            0xd1 => Value::Int(i16::from_be_bytes(self.be()?) as i64),
            0xd2 => Value::Int(i32::from_be_bytes(self.be()?) as i64),
            0xd3 => Value::Int(i64::from_be_bytes(self.be()?)),
            0xd9 => {
                let n = self.u8()? as u64;
                Value::String(self.str_body(n)?)
            }
            0xda => {
                let n = self.u16()?;
                Value::String(self.str_body(n)?)
            }
            0xdb => {
                let n = self.u32()?;
                Value::String(self.str_body(n)?)
            }
            0xdc => {
                let n = self.u16()?;
                return self.array(n, depth, offset);
            }
            0xdd => {
                let n = self.u32()?;
                return self.array(n, depth, offset);
            }
            0xde => {
                let n = self.u16()?;
                return self.map(n, depth, offset);
            }
            0xdf => {
                let n = self.u32()?;
                return self.map(n, depth, offset);
            }
            0xe0..=0xff => Value::Int(m as i8 as i64),
        })
    }

    fn str_range(&mut self, n: u64) -> Result<(usize, usize), DecodeError> {
        let start = self.pos;
        let bytes = self.take(n)?;
        if std::str::from_utf8(bytes).is_err() {
            return Err(self.err_at(start, DecodeErrorKind::InvalidUtf8));
        }
        Ok((start, self.pos))
    }

    fn str_body(&mut self, n: u64) -> Result<String, DecodeError> {
        let (a, b) = self.str_range(n)?;
        Ok(String::from_utf8_lossy(&self.input[a..b]).into_owned())
    }

    fn array(&mut self, n: u64, depth: usize, offset: usize) -> Result<Value, DecodeError> {
        self.check_container("array", n, 1, depth, offset)?;
        // Reserve nothing: a header may claim up to the bytes left, and 64 nested headers
        // would hold 64 such reservations at once. Growth is paid for by decoded items.
        let mut items = Vec::new();
        for i in 0..n as usize {
            self.path.push(Seg::Index(i));
            let item = self.value(depth + 1);
            self.path.pop();
            items.push(item?);
        }
        Ok(Value::Array(items))
    }

    /// Reads a map key: str or bin (what `strict_map_key=True` allows); anything else is
    /// an error naming it.
    fn key(&mut self) -> Result<RawKey, DecodeError> {
        let offset = self.pos;
        self.count(1, offset)?;
        let m = self.u8()?;
        let (n, bin) = match m {
            0xa0..=0xbf => ((m & 0x1f) as u64, false),
            0xd9 | 0xc4 => (self.u8()? as u64, m == 0xc4),
            0xda | 0xc5 => (self.u16()?, m == 0xc5),
            0xdb | 0xc6 => (self.u32()?, m == 0xc6),
            _ => {
                // Name the key: decode scalars, describe containers without reading them.
                let what = match m {
                    0x80..=0x8f | 0xde | 0xdf => "a map".to_string(),
                    0x90..=0x9f | 0xdc | 0xdd => "an array".to_string(),
                    0xc7..=0xc9 | 0xd4..=0xd8 => "an ext value".to_string(),
                    _ => {
                        self.pos = offset;
                        self.elements -= 1;
                        match self.value(0)? {
                            Value::Nil => "nil".to_string(),
                            Value::Bool(b) => format!("bool {b}"),
                            Value::Int(i) => format!("integer {i}"),
                            Value::UInt(u) => format!("integer {u}"),
                            Value::Float(f) => format!("float {f}"),
                            other => other.type_name().to_string(),
                        }
                    }
                };
                return Err(self.err_at(offset, DecodeErrorKind::NonStringKey(what)));
            }
        };
        let (start, end) = if bin {
            let start = self.pos;
            self.take(n)?;
            (start, self.pos)
        } else {
            self.str_range(n)?
        };
        Ok(RawKey {
            start,
            end,
            bin,
            offset,
        })
    }

    fn key_bytes(&self, k: &RawKey) -> &'a [u8] {
        &self.input[k.start..k.end]
    }

    fn describe_key(&self, k: &RawKey) -> String {
        let text = String::from_utf8_lossy(self.key_bytes(k));
        if k.bin {
            format!("binary b{text:?}")
        } else {
            format!("{text:?}")
        }
    }

    fn map(&mut self, n: u64, depth: usize, offset: usize) -> Result<Value, DecodeError> {
        self.check_container("map", n, 2, depth, offset)?;
        let mut entries: Vec<(RawKey, Value)> = Vec::new();
        for _ in 0..n {
            let key = self.key()?;
            self.path.push(Seg::Key(key.start, key.end, key.bin));
            let value = self.value(depth + 1);
            self.path.pop();
            entries.push((key, value?));
        }

        // Duplicates, found by sorting indices (no quadratic scan, no copies of keys).
        let mut order: Vec<usize> = (0..entries.len()).collect();
        let key_of = |i: usize| (entries[i].0.bin, self.key_bytes(&entries[i].0));
        order.sort_unstable_by(|&a, &b| key_of(a).cmp(&key_of(b)));
        if let Some(w) = order.windows(2).find(|w| key_of(w[0]) == key_of(w[1])) {
            let k = entries[w[0].max(w[1])].0;
            return Err(self.err_at(
                k.offset,
                DecodeErrorKind::DuplicateKey(self.describe_key(&k)),
            ));
        }

        // `unpack_array` checks `b"__ndarray__" in obj` first, then `b"__npgeneric__"`.
        let has = |name: &[u8]| {
            entries
                .iter()
                .any(|(k, _)| k.bin && self.key_bytes(k) == name)
        };
        if has(NDARRAY_KEY) {
            return self.ndarray(entries, offset).map(Value::NdArray);
        }
        if has(NPGENERIC_KEY) {
            return self.npgeneric(entries, offset).map(Value::NpScalar);
        }
        let mut map = Vec::with_capacity(entries.len());
        for (k, v) in entries {
            if k.bin {
                let what = self.describe_key(&k);
                return Err(self.err_at(k.offset, DecodeErrorKind::NonStringKey(what)));
            }
            map.push((String::from_utf8_lossy(self.key_bytes(&k)).into_owned(), v));
        }
        Ok(Value::Map(map))
    }

    /// Removes the bin-keyed field `name` from a marker map.
    fn field(
        &self,
        entries: &mut Vec<(RawKey, Value)>,
        name: &'static str,
        offset: usize,
    ) -> Result<Value, DecodeError> {
        match entries
            .iter()
            .position(|(k, _)| k.bin && self.key_bytes(k) == name.as_bytes())
        {
            Some(i) => Ok(entries.swap_remove(i).1),
            None => Err(self.err_at(offset, DecodeErrorKind::MissingField(name))),
        }
    }

    fn field_err(
        &mut self,
        name: &'static str,
        offset: usize,
        kind: DecodeErrorKind,
    ) -> DecodeError {
        self.path.push(Seg::Field(name));
        let e = self.err_at(offset, kind);
        self.path.pop();
        e
    }

    fn dtype_field(
        &mut self,
        entries: &mut Vec<(RawKey, Value)>,
        offset: usize,
    ) -> Result<DType, DecodeError> {
        let v = self.field(entries, "dtype", offset)?;
        // openpi sends `dtype.str` as str; `np.dtype` would take bytes too.
        let parsed = match &v {
            Value::String(s) => DType::parse(s),
            Value::Binary(b) => DType::parse(&String::from_utf8_lossy(b)),
            other => {
                let kind = DecodeErrorKind::FieldType {
                    expected: "a dtype string",
                    found: other.type_name(),
                };
                return Err(self.field_err("dtype", offset, kind));
            }
        };
        parsed.map_err(|e| self.field_err("dtype", offset, e.into()))
    }

    fn ndarray(
        &mut self,
        mut entries: Vec<(RawKey, Value)>,
        offset: usize,
    ) -> Result<NdArray, DecodeError> {
        let dtype = self.dtype_field(&mut entries, offset)?;
        let data = match self.field(&mut entries, "data", offset)? {
            Value::Binary(b) => b,
            other => {
                let kind = DecodeErrorKind::FieldType {
                    expected: "bin data",
                    found: other.type_name(),
                };
                return Err(self.field_err("data", offset, kind));
            }
        };
        let dims = match self.field(&mut entries, "shape", offset)? {
            Value::Array(items) => items,
            other => {
                let kind = DecodeErrorKind::FieldType {
                    expected: "an array of ints",
                    found: other.type_name(),
                };
                return Err(self.field_err("shape", offset, kind));
            }
        };
        if dims.len() > MAX_NDIM {
            return Err(self.field_err("shape", offset, DecodeErrorKind::TooManyDims(dims.len())));
        }
        let mut shape64 = Vec::with_capacity(dims.len());
        for d in &dims {
            match *d {
                Value::Int(i) if i >= 0 => shape64.push(i as u64),
                Value::UInt(u) => shape64.push(u),
                Value::Int(i) => {
                    return Err(self.field_err("shape", offset, DecodeErrorKind::NegativeDim(i)))
                }
                ref other => {
                    let kind = DecodeErrorKind::FieldType {
                        expected: "an int dimension",
                        found: other.type_name(),
                    };
                    return Err(self.field_err("shape", offset, kind));
                }
            }
        }
        let bytes = shape64
            .iter()
            .try_fold(dtype.itemsize() as u64, |acc, &d| acc.checked_mul(d))
            .and_then(|b| usize::try_from(b).ok());
        let Some(expected) = bytes else {
            let kind = DecodeErrorKind::ShapeOverflow {
                shape: shape64,
                dtype,
            };
            return Err(self.field_err("shape", offset, kind));
        };
        if expected != data.len() {
            let kind = DecodeErrorKind::ShapeMismatch {
                shape: shape64,
                dtype,
                expected,
                actual: data.len(),
            };
            return Err(self.field_err("shape", offset, kind));
        }
        // Every dimension is <= expected bytes here, so none overflows usize.
        let shape = shape64.into_iter().map(|d| d as usize).collect();
        Ok(NdArray { dtype, shape, data })
    }

    /// `np.dtype(dtype).type(data)`, where `data` is the `obj.item()` Python value.
    fn npgeneric(
        &mut self,
        mut entries: Vec<(RawKey, Value)>,
        offset: usize,
    ) -> Result<NdArray, DecodeError> {
        let dtype = self.dtype_field(&mut entries, offset)?;
        let v = self.field(&mut entries, "data", offset)?;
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
        result.map_err(|kind| self.field_err("data", offset, kind))
    }
}
