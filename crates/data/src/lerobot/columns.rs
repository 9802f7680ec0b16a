//! Arrow column readers for LeRobot parquet files (codebase v3.0 and v2.1 alike): reading a
//! file's columns, and turning a column into integers, floats, `shape`-sized vectors, strings or
//! bytes with errors that name the file, the column and the row.
//!
//! The column types accepted are those `datasets` / pandas write for LeRobot's features (any
//! integer width, float32 or float64, fixed-size or variable lists, dictionary-encoded strings).

use std::fs::File;
use std::path::Path;

use arrow_array::cast::AsArray;
use arrow_array::types::*;
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::DataType;
use parquet::arrow::arrow_reader::{ParquetRecordBatchReaderBuilder, RowSelection};
use parquet::arrow::ProjectionMask;

use crate::{Error, Result};

/// Reads the named top-level columns (those present; all when `columns` is `None`) of a parquet
/// file, optionally only the selected rows.
pub(crate) fn read_parquet(
    path: &Path,
    columns: Option<&[&str]>,
    selection: Option<RowSelection>,
) -> Result<Vec<RecordBatch>> {
    let builder = open_parquet(path)?;
    let builder = match columns {
        Some(cols) => {
            let roots: Vec<usize> = builder
                .schema()
                .fields()
                .iter()
                .enumerate()
                .filter(|(_, f)| cols.contains(&f.name().as_str()))
                .map(|(i, _)| i)
                .collect();
            let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
            builder.with_projection(mask)
        }
        None => builder,
    };
    let builder = match selection {
        Some(sel) => builder.with_row_selection(sel),
        None => builder,
    };
    let reader = builder
        .with_batch_size(8192)
        .build()
        .map_err(|e| Error::format(path, format!("cannot read parquet: {e}")))?;
    reader
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| Error::format(path, format!("cannot read parquet: {e}")))
}

/// Context for column errors: file, column, first row of the batch.
pub(crate) struct Col<'a> {
    pub path: &'a Path,
    pub column: &'a str,
    pub row0: usize,
}

pub(crate) fn col<'a>(path: &'a Path, column: &'a str, row0: usize) -> Col<'a> {
    Col { path, column, row0 }
}

impl Col<'_> {
    fn err(&self, what: impl std::fmt::Display) -> Error {
        Error::format(self.path, format!("column {:?}: {what}", self.column))
    }
    pub(super) fn row_err(&self, row: usize, what: impl std::fmt::Display) -> Error {
        Error::format(
            self.path,
            format!("column {:?}, row {}: {what}", self.column, self.row0 + row),
        )
    }
}

fn no_nulls(a: &dyn Array, c: &Col) -> Result<()> {
    if a.null_count() > 0 {
        let row = (0..a.len()).find(|&i| a.is_null(i)).unwrap_or(0);
        return Err(c.row_err(row, "null value"));
    }
    Ok(())
}

/// Integer column values (any integer type).
pub(crate) fn ints(a: &dyn Array, c: &Col) -> Result<Vec<i64>> {
    no_nulls(a, c)?;
    macro_rules! prim {
        ($t:ty) => {
            a.as_primitive::<$t>()
                .values()
                .iter()
                .map(|&v| v as i64)
                .collect()
        };
    }
    Ok(match a.data_type() {
        DataType::Int64 => a.as_primitive::<Int64Type>().values().to_vec(),
        DataType::Int32 => prim!(Int32Type),
        DataType::Int16 => prim!(Int16Type),
        DataType::Int8 => prim!(Int8Type),
        DataType::UInt64 => prim!(UInt64Type),
        DataType::UInt32 => prim!(UInt32Type),
        DataType::UInt16 => prim!(UInt16Type),
        DataType::UInt8 => prim!(UInt8Type),
        t => return Err(c.err(format!("expected integers, found {t}"))),
    })
}

/// Float column values (float or integer types).
pub(crate) fn floats(a: &dyn Array, c: &Col) -> Result<Vec<f64>> {
    no_nulls(a, c)?;
    Ok(match a.data_type() {
        DataType::Float64 => a.as_primitive::<Float64Type>().values().to_vec(),
        DataType::Float32 => a
            .as_primitive::<Float32Type>()
            .values()
            .iter()
            .map(|&v| v as f64)
            .collect(),
        t if t.is_integer() => ints(a, c)?.into_iter().map(|v| v as f64).collect(),
        t => return Err(c.err(format!("expected numbers, found {t}"))),
    })
}

fn float_values_f32(a: &dyn Array, c: &Col) -> Result<Vec<f32>> {
    Ok(match a.data_type() {
        DataType::Float32 => a.as_primitive::<Float32Type>().values().to_vec(),
        DataType::Float64 => a
            .as_primitive::<Float64Type>()
            .values()
            .iter()
            .map(|&v| v as f32)
            .collect(),
        t => return Err(c.err(format!("expected float32/float64 values, found {t}"))),
    })
}

/// A vector column (FixedSizeList / List / LargeList of Float32 or Float64; a plain float column
/// when `dim == 1`) as `len × dim` row-major values; every row must hold `dim` values.
pub(crate) fn vectors(a: &dyn Array, dim: usize, c: &Col) -> Result<Vec<f32>> {
    no_nulls(a, c)?;
    let n = a.len();
    let check_len = |row: usize, len: usize| -> Result<()> {
        if len != dim {
            return Err(c.row_err(
                row,
                format!("has {len} values, meta/info.json gives shape [{dim}]"),
            ));
        }
        Ok(())
    };
    match a.data_type() {
        DataType::FixedSizeList(_, size) => {
            let l = a.as_fixed_size_list();
            check_len(0, *size as usize)?;
            let values = l.values();
            if values.null_count() > 0 {
                return Err(c.err("null values inside the lists"));
            }
            let all = float_values_f32(values.as_ref(), c)?;
            let off = l.offset() * dim;
            Ok(all[off..off + n * dim].to_vec())
        }
        DataType::List(_) | DataType::LargeList(_) => {
            let (offsets, values) = list_parts(a).expect("a List or LargeList");
            if values.null_count() > 0 {
                return Err(c.err("null values inside the lists"));
            }
            let all = float_values_f32(values.as_ref(), c)?;
            let mut out = Vec::with_capacity(n * dim);
            for r in 0..n {
                let (s, e) = (offsets[r], offsets[r + 1]);
                check_len(r, e - s)?;
                out.extend_from_slice(&all[s..e]);
            }
            Ok(out)
        }
        DataType::Float32 | DataType::Float64 => {
            if dim != 1 {
                return Err(c.err(format!(
                    "is a scalar column but meta/info.json gives shape [{dim}]"
                )));
            }
            float_values_f32(a, c)
        }
        t => Err(c.err(format!("expected a list of floats, found {t}"))),
    }
}

pub(super) fn string_at(a: &dyn Array, i: usize) -> Option<String> {
    if a.is_null(i) {
        return None;
    }
    match a.data_type() {
        DataType::Utf8 => Some(a.as_string::<i32>().value(i).to_string()),
        DataType::LargeUtf8 => Some(a.as_string::<i64>().value(i).to_string()),
        DataType::Utf8View => Some(a.as_string_view().value(i).to_string()),
        DataType::Dictionary(_, _) => {
            let d = a.as_any_dictionary();
            let key = d.normalized_keys()[i];
            string_at(d.values().as_ref(), key)
        }
        _ => None,
    }
}

pub(crate) fn is_string(t: &DataType) -> bool {
    match t {
        DataType::Utf8 | DataType::LargeUtf8 | DataType::Utf8View => true,
        DataType::Dictionary(_, v) => is_string(v),
        _ => false,
    }
}

/// A string column.
pub(crate) fn strings(a: &dyn Array, c: &Col) -> Result<Vec<String>> {
    if !is_string(a.data_type()) {
        return Err(c.err(format!("expected strings, found {}", a.data_type())));
    }
    (0..a.len())
        .map(|i| string_at(a, i).ok_or_else(|| c.row_err(i, "null value")))
        .collect()
}

/// A list-of-strings column (a plain string column gives one-element lists).
pub(crate) fn string_lists(a: &dyn Array, c: &Col) -> Result<Vec<Vec<String>>> {
    let list = |values: &dyn Array, s: usize, e: usize| -> Result<Vec<String>> {
        (s..e)
            .map(|j| string_at(values, j).ok_or_else(|| c.err("null string inside a list")))
            .collect()
    };
    if let Some((o, values)) = list_parts(a) {
        return (0..a.len())
            .map(|i| list(values.as_ref(), o[i], o[i + 1]))
            .collect();
    }
    match a.data_type() {
        t if is_string(t) => Ok(strings(a, c)?.into_iter().map(|s| vec![s]).collect()),
        t => Err(c.err(format!("expected a list of strings, found {t}"))),
    }
}

/// A List or LargeList column's value offsets (`len + 1` of them: row `i` is
/// `values[o[i]..o[i + 1]]`) and values; `None` for other types.
fn list_parts(a: &dyn Array) -> Option<(Vec<usize>, ArrayRef)> {
    match a.data_type() {
        DataType::List(_) => {
            let l = a.as_list::<i32>();
            Some((
                l.value_offsets().iter().map(|&o| o as usize).collect(),
                l.values().clone(),
            ))
        }
        DataType::LargeList(_) => {
            let l = a.as_list::<i64>();
            Some((
                l.value_offsets().iter().map(|&o| o as usize).collect(),
                l.values().clone(),
            ))
        }
        _ => None,
    }
}

pub(super) fn binary_at(a: &dyn Array, i: usize) -> Option<Vec<u8>> {
    if a.is_null(i) {
        return None;
    }
    match a.data_type() {
        DataType::Binary => Some(a.as_binary::<i32>().value(i).to_vec()),
        DataType::LargeBinary => Some(a.as_binary::<i64>().value(i).to_vec()),
        DataType::BinaryView => Some(a.as_binary_view().value(i).to_vec()),
        _ => None,
    }
}

pub(super) fn column<'b>(batch: &'b RecordBatch, path: &Path, name: &str) -> Result<&'b dyn Array> {
    batch
        .column_by_name(name)
        .map(|a| a.as_ref())
        .ok_or_else(|| Error::format(path, format!("missing column {name:?}")))
}

/// The number of rows of a parquet file (from its footer; no column is read).
pub(super) fn parquet_rows(path: &Path) -> Result<usize> {
    let b = open_parquet(path)?;
    Ok(b.metadata().file_metadata().num_rows() as usize)
}

/// A parquet file opened and its footer read, ready to read columns.
fn open_parquet(path: &Path) -> Result<ParquetRecordBatchReaderBuilder<File>> {
    let file = File::open(path).map_err(|e| Error::io(path, e))?;
    ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| Error::format(path, format!("not a readable parquet file: {e}")))
}
