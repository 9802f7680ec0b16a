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

//!
//! # Layout
//!
//! * this file: the [`Value`] tree and its accessors, the error types, [`Limits`], and the
//!   two entry points [`encode`] and [`decode`];
//! * `tree.rs`: the walk between [`Value`]s and bytes — markers dispatched, arrays and maps
//!   recursed into, map keys (str or bin) checked, duplicate keys refused, marker maps handed
//!   to the numpy layer;
//! * `numpy.rs`: the numpy layer — [`DType`] parsing, [`Element`], [`NdArray`] with its shape
//!   and data checks, and the `__ndarray__` / `__npgeneric__` maps in both directions;
//! * `wire.rs`: the byte layer on the `rmp` crate (markers, lengths, numbers), with the limits,
//!   offsets and `$.path`s every error carries; its module doc says why `rmpv` is not used.

mod numpy;
mod tree;
mod wire;

pub use numpy::{f16, ArrayError, DType, DTypeError, Element, NdArray, MAX_NDIM};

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
/// # Errors
/// A string, binary, array or map longer than `u32::MAX`, or a [`Value::NpScalar`] that does
/// not hold exactly one element.
pub fn encode(value: &Value) -> Result<Vec<u8>, EncodeError> {
    tree::encode(value)
}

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
    tree::decode(bytes, limits)
}
