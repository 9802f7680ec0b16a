//! The value tree ⇄ msgpack: the walk between [`Value`]s and the byte layer ([`super::wire`]).
//!
//! Decoding reads one value per marker, recursing into arrays and maps with the path kept for
//! errors; map keys must be str or bin (what `strict_map_key=True` allows), duplicate keys are
//! refused, and a map that carries the bin key `__ndarray__` (or else `__npgeneric__`) is handed
//! to the numpy layer ([`super::numpy`]), as `unpack_array`'s `object_hook` does. Encoding writes
//! the tree back the way `msgpack_numpy.packb` writes the corresponding Python object.

use rmp::decode as rd;
use rmp::Marker;

use super::numpy::{self, FieldError, NDARRAY_KEY, NPGENERIC_KEY};
use super::wire::{Reader, Seg, Writer};
use super::{DecodeError, DecodeErrorKind, EncodeError, Limits, Value};

// ---------------------------------------------------------------------------------------------
// decoding
// ---------------------------------------------------------------------------------------------

/// See [`super::decode`].
pub(super) fn decode(bytes: &[u8], limits: &Limits) -> Result<Value, DecodeError> {
    let mut r = Reader::new(bytes, limits);
    if bytes.len() > limits.max_bytes {
        return Err(r.err_at(
            0,
            DecodeErrorKind::TooLarge {
                len: bytes.len(),
                max: limits.max_bytes,
            },
        ));
    }
    let value = value(&mut r, 0)?;
    if r.pos() != bytes.len() {
        let count = bytes.len() - r.pos();
        return Err(r.err_at(r.pos(), DecodeErrorKind::TrailingBytes { count }));
    }
    Ok(value)
}

/// A map key still pointing into the input.
#[derive(Clone, Copy)]
struct RawKey {
    start: usize,
    end: usize,
    bin: bool,
    offset: usize,
}

/// One value at `depth` (the number of arrays and maps around it).
fn value(r: &mut Reader<'_>, depth: usize) -> Result<Value, DecodeError> {
    let offset = r.pos();
    r.count(1, offset)?;
    Ok(match r.peek()? {
        Marker::FixPos(_) => Value::Int(r.rmp(rd::read_pfix)? as i64),
        Marker::FixNeg(_) => Value::Int(r.rmp(rd::read_nfix)? as i64),
        Marker::Null => {
            r.rmp(rd::read_nil)?;
            Value::Nil
        }
        Marker::True | Marker::False => Value::Bool(r.rmp(rd::read_bool)?),
        Marker::U8 => Value::Int(r.rmp(rd::read_u8)? as i64),
        Marker::U16 => Value::Int(r.rmp(rd::read_u16)? as i64),
        Marker::U32 => Value::Int(r.rmp(rd::read_u32)? as i64),
        Marker::U64 => {
            let u = r.rmp(rd::read_u64)?;
            match i64::try_from(u) {
                Ok(i) => Value::Int(i),
                Err(_) => Value::UInt(u),
            }
        }
        Marker::I8 => Value::Int(r.rmp(rd::read_i8)? as i64),
        Marker::I16 => Value::Int(r.rmp(rd::read_i16)? as i64),
        Marker::I32 => Value::Int(r.rmp(rd::read_i32)? as i64),
        Marker::I64 => Value::Int(r.rmp(rd::read_i64)?),
        Marker::F32 => Value::Float(r.rmp(rd::read_f32)? as f64),
        Marker::F64 => Value::Float(r.rmp(rd::read_f64)?),
        Marker::FixStr(_) | Marker::Str8 | Marker::Str16 | Marker::Str32 => {
            let n = r.rmp(rd::read_str_len)?;
            Value::String(r.str_body(n as u64)?)
        }
        Marker::Bin8 | Marker::Bin16 | Marker::Bin32 => {
            let n = r.rmp(rd::read_bin_len)?;
            Value::Binary(r.take(n as u64)?.to_vec())
        }
        Marker::FixArray(_) | Marker::Array16 | Marker::Array32 => {
            let n = r.rmp(rd::read_array_len)?;
            return array(r, n as u64, depth, offset);
        }
        Marker::FixMap(_) | Marker::Map16 | Marker::Map32 => {
            let n = r.rmp(rd::read_map_len)?;
            return map(r, n as u64, depth, offset);
        }
        Marker::FixExt1
        | Marker::FixExt2
        | Marker::FixExt4
        | Marker::FixExt8
        | Marker::FixExt16
        | Marker::Ext8
        | Marker::Ext16
        | Marker::Ext32 => {
            let ty = r.rmp(rd::read_ext_meta)?.typeid;
            return Err(r.err_at(offset, DecodeErrorKind::UnsupportedExt(ty)));
        }
        Marker::Reserved => return Err(r.err_at(offset, DecodeErrorKind::ReservedMarker)),
    })
}

fn array(r: &mut Reader<'_>, n: u64, depth: usize, offset: usize) -> Result<Value, DecodeError> {
    r.check_container("array", n, 1, depth, offset)?;
    // Reserve nothing: a header may claim up to the bytes left, and 64 nested headers
    // would hold 64 such reservations at once. Growth is paid for by decoded items.
    let mut items = Vec::new();
    for i in 0..n as usize {
        r.push(Seg::Index(i));
        let item = value(r, depth + 1);
        r.pop();
        items.push(item?);
    }
    Ok(Value::Array(items))
}

/// Reads a map key: str or bin (what `strict_map_key=True` allows); anything else is
/// an error naming it.
fn key(r: &mut Reader<'_>) -> Result<RawKey, DecodeError> {
    let offset = r.pos();
    r.count(1, offset)?;
    let (start, end, bin) = match r.peek()? {
        Marker::FixStr(_) | Marker::Str8 | Marker::Str16 | Marker::Str32 => {
            let n = r.rmp(rd::read_str_len)?;
            let (start, end) = r.str_range(n as u64)?;
            (start, end, false)
        }
        Marker::Bin8 | Marker::Bin16 | Marker::Bin32 => {
            let n = r.rmp(rd::read_bin_len)?;
            let start = r.pos();
            r.take(n as u64)?;
            (start, r.pos(), true)
        }
        m => {
            let what = non_string_key(r, m)?;
            return Err(r.err_at(offset, DecodeErrorKind::NonStringKey(what)));
        }
    };
    Ok(RawKey {
        start,
        end,
        bin,
        offset,
    })
}

/// Names a key that is not str or bin: scalars decoded, containers described without reading
/// them.
fn non_string_key(r: &mut Reader<'_>, m: Marker) -> Result<String, DecodeError> {
    Ok(match m {
        Marker::FixMap(_) | Marker::Map16 | Marker::Map32 => "a map".to_string(),
        Marker::FixArray(_) | Marker::Array16 | Marker::Array32 => "an array".to_string(),
        Marker::FixExt1
        | Marker::FixExt2
        | Marker::FixExt4
        | Marker::FixExt8
        | Marker::FixExt16
        | Marker::Ext8
        | Marker::Ext16
        | Marker::Ext32 => "an ext value".to_string(),
        _ => {
            // The key was counted; reading it again as a value counts it again.
            r.uncount();
            match value(r, 0)? {
                Value::Nil => "nil".to_string(),
                Value::Bool(b) => format!("bool {b}"),
                Value::Int(i) => format!("integer {i}"),
                Value::UInt(u) => format!("integer {u}"),
                Value::Float(f) => format!("float {f}"),
                other => other.type_name().to_string(),
            }
        }
    })
}

fn describe_key(r: &Reader<'_>, k: &RawKey) -> String {
    let text = String::from_utf8_lossy(r.slice(k.start, k.end));
    if k.bin {
        format!("binary b{text:?}")
    } else {
        format!("{text:?}")
    }
}

fn map(r: &mut Reader<'_>, n: u64, depth: usize, offset: usize) -> Result<Value, DecodeError> {
    r.check_container("map", n, 2, depth, offset)?;
    let mut entries: Vec<(RawKey, Value)> = Vec::new();
    for _ in 0..n {
        let key = key(r)?;
        r.push(Seg::Key(key.start, key.end, key.bin));
        let value = value(r, depth + 1);
        r.pop();
        entries.push((key, value?));
    }
    refuse_duplicate_keys(r, &entries)?;

    // `unpack_array` checks `b"__ndarray__" in obj` first, then `b"__npgeneric__"`.
    let has = |name: &[u8]| {
        entries
            .iter()
            .any(|(k, _)| k.bin && r.slice(k.start, k.end) == name)
    };
    if has(NDARRAY_KEY) {
        let array = numpy::ndarray_fields(fields(r, &mut entries));
        return array
            .map(Value::NdArray)
            .map_err(|e| field_error(r, offset, e));
    }
    if has(NPGENERIC_KEY) {
        let scalar = numpy::npgeneric_fields(fields(r, &mut entries));
        return scalar
            .map(Value::NpScalar)
            .map_err(|e| field_error(r, offset, e));
    }
    let mut map = Vec::with_capacity(entries.len());
    for (k, v) in entries {
        if k.bin {
            let what = describe_key(r, &k);
            return Err(r.err_at(k.offset, DecodeErrorKind::NonStringKey(what)));
        }
        map.push((
            String::from_utf8_lossy(r.slice(k.start, k.end)).into_owned(),
            v,
        ));
    }
    Ok(Value::Map(map))
}

/// Duplicates, found by sorting indices (no quadratic scan, no copies of keys); the error is at
/// the later occurrence.
fn refuse_duplicate_keys(r: &Reader<'_>, entries: &[(RawKey, Value)]) -> Result<(), DecodeError> {
    let mut order: Vec<usize> = (0..entries.len()).collect();
    let key_of = |i: usize| {
        (
            entries[i].0.bin,
            r.slice(entries[i].0.start, entries[i].0.end),
        )
    };
    order.sort_unstable_by(|&a, &b| key_of(a).cmp(&key_of(b)));
    if let Some(w) = order.windows(2).find(|w| key_of(w[0]) == key_of(w[1])) {
        let k = entries[w[0].max(w[1])].0;
        return Err(r.err_at(k.offset, DecodeErrorKind::DuplicateKey(describe_key(r, &k))));
    }
    Ok(())
}

/// What the numpy layer reads a marker map through: `name` → the value of the bin key `name`,
/// removed from the entries.
fn fields<'e>(
    r: &'e Reader<'_>,
    entries: &'e mut Vec<(RawKey, Value)>,
) -> impl FnMut(&'static str) -> Option<Value> + 'e {
    move |name| {
        entries
            .iter()
            .position(|(k, _)| k.bin && r.slice(k.start, k.end) == name.as_bytes())
            .map(|i| entries.swap_remove(i).1)
    }
}

/// A numpy-layer error at the marker map's path (plus the field) and offset.
fn field_error(r: &mut Reader<'_>, offset: usize, e: FieldError) -> DecodeError {
    r.err_in_field(e.field, offset, e.kind)
}

// ---------------------------------------------------------------------------------------------
// encoding
// ---------------------------------------------------------------------------------------------

/// See [`super::encode`].
pub(super) fn encode(value: &Value) -> Result<Vec<u8>, EncodeError> {
    let mut w = Writer::default();
    write_value(&mut w, value)?;
    Ok(w.into_bytes())
}

fn write_value(w: &mut Writer, value: &Value) -> Result<(), EncodeError> {
    match value {
        Value::Nil => w.nil(),
        Value::Bool(b) => w.bool(*b),
        Value::Int(i) => w.int(*i),
        Value::UInt(u) => w.uint(*u),
        Value::Float(f) => w.f64(*f),
        Value::String(s) => w.str(s)?,
        Value::Binary(b) => w.bin(b)?,
        Value::Array(items) => {
            w.array_len(items.len())?;
            for item in items {
                write_value(w, item)?;
            }
        }
        Value::Map(entries) => {
            w.map_len(entries.len())?;
            for (k, v) in entries {
                w.str(k)?;
                write_value(w, v)?;
            }
        }
        Value::NdArray(a) => numpy::write_ndarray(w, a)?,
        Value::NpScalar(a) => numpy::write_npscalar(w, a)?,
    }
    Ok(())
}
