//! The msgpack byte layer, on the [`rmp`] crate: markers ([`rmp::Marker`]), the headers and
//! numbers after them (`rmp::decode::read_*`) and every encoding (`rmp::encode::write_*`) are
//! rmp's. What this file adds is what a decoder facing the network needs around them:
//!
//! * [`Reader`]: a cursor over the whole input that knows its byte offset, hands out str and bin
//!   bodies as slices of the input (nothing is reserved for a declared length), enforces
//!   [`Limits`] — depth, value count, and every array/map header checked against the bytes left
//!   *before* anything is read for it — and keeps the path into the value tree, so that every
//!   error is a [`DecodeError`] with its `$.path`, kind and offset;
//! * [`Writer`]: rmp's smallest-form writers (the choices msgpack-python makes), with lengths
//!   over `u32::MAX` refused as [`EncodeError::TooLong`] instead of truncated.
//!
//! Why `rmp` and not `rmpv` (the value crate on top of it; rmpv 1.3.1 read for this):
//!
//! * `rmpv::decode::read_value_with_max_depth` counts calls, not nesting: an array or map level
//!   costs two and every str, bin or ext body more, so [`Limits::max_depth`] ("a flat map is
//!   depth 1") cannot be expressed with it;
//! * it reads the reserved byte `0xc1` as nil, which this decoder refuses;
//! * it neither checks a declared array/map length against the bytes left nor counts values, so
//!   `LengthExceedsInput` and [`Limits::max_elements`] could only be checked after the work;
//! * a bin or str header reserves `min(len, 64 KiB)` before reading, four times what
//!   `tests/alloc.rs` lets a 5-byte hostile input cost (16 KiB);
//! * its errors carry neither a byte offset nor a place in the tree (truncation is an
//!   `io::Error`), so `$.path`, `at byte N` and the needed/left counts of [`DecodeError`] would be
//!   lost, and its map keys are arbitrary values, to be checked again afterwards without offsets.
//!
//! It keeps bin and str apart and does not pre-allocate arrays or maps; the rest ruled it out.

use std::convert::Infallible;

use rmp::decode::bytes::BytesReadError;
use rmp::decode::{Bytes, ValueReadError};
use rmp::encode::buffer::ByteBuf;
use rmp::encode::ValueWriteError;
use rmp::Marker;

use super::{DecodeError, DecodeErrorKind, EncodeError, Limits};

// ---------------------------------------------------------------------------------------------
// reading
// ---------------------------------------------------------------------------------------------

/// One step of the path from the root to the value being read.
#[derive(Clone, Copy)]
pub(super) enum Seg {
    /// A map key: byte range in the input, and whether it was bin.
    Key(usize, usize, bool),
    Index(usize),
    /// A field of an ndarray/npgeneric map, named in an error about it.
    Field(&'static str),
}

/// The decoding cursor: input, offset, limits, values counted so far, and the path.
pub(super) struct Reader<'a> {
    input: &'a [u8],
    pos: usize,
    limits: &'a Limits,
    elements: usize,
    path: Vec<Seg>,
}

/// A path step as `$.path` shows it: `.key` for plain str keys, `["odd key"]` otherwise, and
/// `[b"key"]` for bin keys.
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

impl<'a> Reader<'a> {
    pub(super) fn new(input: &'a [u8], limits: &'a Limits) -> Self {
        Reader {
            input,
            pos: 0,
            limits,
            elements: 0,
            path: Vec::new(),
        }
    }

    /// The offset of the next byte to read.
    pub(super) fn pos(&self) -> usize {
        self.pos
    }

    /// Bytes `start..end` of the input (a range this reader handed out).
    pub(super) fn slice(&self, start: usize, end: usize) -> &'a [u8] {
        &self.input[start..end]
    }

    pub(super) fn push(&mut self, seg: Seg) {
        self.path.push(seg);
    }

    pub(super) fn pop(&mut self) {
        self.path.pop();
    }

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

    /// An error at the current path.
    pub(super) fn err_at(&self, offset: usize, kind: DecodeErrorKind) -> DecodeError {
        DecodeError {
            path: self.path_string(),
            offset,
            kind,
        }
    }

    /// An error at the current path plus `.field` (when given).
    pub(super) fn err_in_field(
        &mut self,
        field: Option<&'static str>,
        offset: usize,
        kind: DecodeErrorKind,
    ) -> DecodeError {
        let Some(f) = field else {
            return self.err_at(offset, kind);
        };
        self.path.push(Seg::Field(f));
        let e = self.err_at(offset, kind);
        self.path.pop();
        e
    }

    fn remaining(&self) -> usize {
        self.input.len() - self.pos
    }

    fn truncated(&self, needed: u64) -> DecodeError {
        let available = self.remaining();
        self.err_at(self.pos, DecodeErrorKind::Truncated { needed, available })
    }

    /// The marker of the next value, not consumed.
    pub(super) fn peek(&self) -> Result<Marker, DecodeError> {
        match self.input.get(self.pos) {
            Some(&m) => Ok(Marker::from_u8(m)),
            None => Err(self.truncated(1)),
        }
    }

    /// Runs one of rmp's readers (`rmp::decode::read_*`: a marker and what follows it, up to the
    /// body) at the current offset and moves past what it read; running out of input is
    /// [`DecodeErrorKind::Truncated`] at the offset of the read that failed.
    pub(super) fn rmp<T>(
        &mut self,
        read: impl FnOnce(&mut Bytes<'a>) -> Result<T, ValueReadError<BytesReadError>>,
    ) -> Result<T, DecodeError> {
        let mut bytes = Bytes::new(&self.input[self.pos..]);
        match read(&mut bytes) {
            Ok(v) => {
                self.pos += bytes.position() as usize;
                Ok(v)
            }
            Err(ValueReadError::InvalidMarkerRead(e) | ValueReadError::InvalidDataRead(e)) => {
                let position = bytes.position() as usize;
                let (needed, available) = match e {
                    BytesReadError::InsufficientBytes {
                        expected, actual, ..
                    } => (expected as u64, actual),
                    _ => (1, self.remaining() - position),
                };
                let kind = DecodeErrorKind::Truncated { needed, available };
                Err(self.err_at(self.pos + position, kind))
            }
            // Cannot happen: callers run the reader of the marker they peeked.
            Err(ValueReadError::TypeMismatch(_)) => Err(self.truncated(1)),
        }
    }

    /// The next `n` bytes (a str or bin body), borrowed from the input.
    pub(super) fn take(&mut self, n: u64) -> Result<&'a [u8], DecodeError> {
        if n > self.remaining() as u64 {
            return Err(self.truncated(n));
        }
        let start = self.pos;
        self.pos += n as usize;
        Ok(&self.input[start..self.pos])
    }

    /// A str body of `n` bytes, checked to be UTF-8; its byte range in the input.
    pub(super) fn str_range(&mut self, n: u64) -> Result<(usize, usize), DecodeError> {
        let start = self.pos;
        let bytes = self.take(n)?;
        if std::str::from_utf8(bytes).is_err() {
            return Err(self.err_at(start, DecodeErrorKind::InvalidUtf8));
        }
        Ok((start, self.pos))
    }

    /// A str body of `n` bytes as a `String`.
    pub(super) fn str_body(&mut self, n: u64) -> Result<String, DecodeError> {
        let (a, b) = self.str_range(n)?;
        Ok(String::from_utf8_lossy(&self.input[a..b]).into_owned())
    }

    /// Counts `n` more values against [`Limits::max_elements`].
    pub(super) fn count(&mut self, n: u64, offset: usize) -> Result<(), DecodeError> {
        let max = self.limits.max_elements;
        match (self.elements as u64).checked_add(n) {
            Some(total) if total <= max as u64 => {
                self.elements = total as usize;
                Ok(())
            }
            _ => Err(self.err_at(offset, DecodeErrorKind::TooManyElements { max })),
        }
    }

    /// Takes back one value counted by [`Self::count`] (a key read again as a value).
    pub(super) fn uncount(&mut self) {
        self.elements -= 1;
    }

    /// Refuses a container header before anything is reserved for it: too deep, more entries
    /// than the bytes left could hold (`min_bytes_each` per entry), or more than the value
    /// limit allows.
    pub(super) fn check_container(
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
}

// ---------------------------------------------------------------------------------------------
// writing
// ---------------------------------------------------------------------------------------------

/// The encoding buffer. Every value takes msgpack's smallest form, as msgpack-python writes it:
/// non-negative integers unsigned, negative ones in the smallest signed format, floats always
/// float64, str8 and bin8 where they fit.
#[derive(Default)]
pub(super) struct Writer {
    buf: ByteBuf,
}

/// What rmp's writers return on a `ByteBuf`, which cannot fail.
fn done<T>(r: Result<T, ValueWriteError<Infallible>>) -> T {
    match r {
        Ok(v) => v,
        Err(ValueWriteError::InvalidMarkerWrite(e) | ValueWriteError::InvalidDataWrite(e)) => {
            match e {}
        }
    }
}

fn len32(what: &'static str, len: usize) -> Result<u32, EncodeError> {
    u32::try_from(len).map_err(|_| EncodeError::TooLong { what, len })
}

impl Writer {
    pub(super) fn into_bytes(self) -> Vec<u8> {
        self.buf.into_vec()
    }

    pub(super) fn nil(&mut self) {
        let Ok(()) = rmp::encode::write_nil(&mut self.buf);
    }

    pub(super) fn bool(&mut self, b: bool) {
        let Ok(()) = rmp::encode::write_bool(&mut self.buf, b);
    }

    pub(super) fn uint(&mut self, v: u64) {
        done(rmp::encode::write_uint(&mut self.buf, v));
    }

    pub(super) fn int(&mut self, v: i64) {
        done(rmp::encode::write_sint(&mut self.buf, v));
    }

    pub(super) fn f64(&mut self, v: f64) {
        done(rmp::encode::write_f64(&mut self.buf, v));
    }

    pub(super) fn str(&mut self, s: &str) -> Result<(), EncodeError> {
        len32("string", s.len())?;
        done(rmp::encode::write_str(&mut self.buf, s));
        Ok(())
    }

    pub(super) fn bin(&mut self, b: &[u8]) -> Result<(), EncodeError> {
        len32("binary", b.len())?;
        done(rmp::encode::write_bin(&mut self.buf, b));
        Ok(())
    }

    pub(super) fn array_len(&mut self, len: usize) -> Result<(), EncodeError> {
        let len = len32("array", len)?;
        done(rmp::encode::write_array_len(&mut self.buf, len));
        Ok(())
    }

    pub(super) fn map_len(&mut self, len: usize) -> Result<(), EncodeError> {
        let len = len32("map", len)?;
        done(rmp::encode::write_map_len(&mut self.buf, len));
        Ok(())
    }
}
