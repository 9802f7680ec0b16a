//! LeRobot metadata files (codebase v3.0 and v2.1): reading `meta/info.json` (its `features` in
//! file order, their shapes, which are depth maps) and the JSON Lines files of v2.1 (`meta/*.jsonl`,
//! also accepted for v3.0 tasks), and expanding the `data_path` / `video_path` templates.
//!
//! The templates are Python `str.format` strings, as lerobot's `datasets/utils.py` writes them:
//! v3.0 `data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet`, v2.1
//! `data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet`.

use std::path::Path;

use serde_json::Value;

use super::fmt_err;
use crate::{Error, Result};

pub(super) fn read_json(path: &Path) -> Result<Value> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| fmt_err(path, format!("invalid JSON: {e}")))
}

pub(super) fn read_jsonl(path: &Path) -> Result<Vec<Value>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l)
                .map_err(|e| fmt_err(path, format!("line {}: invalid JSON: {e}", i + 1)))
        })
        .collect()
}

/// The keys of info.json's `features` object in file order (serde_json's map is sorted).
pub(super) fn feature_order(text: &str) -> Vec<String> {
    use serde::de::{Deserializer, IgnoredAny, MapAccess, Visitor};
    struct Keys(Vec<String>);
    impl<'de> serde::Deserialize<'de> for Keys {
        fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
            struct V;
            impl<'de> Visitor<'de> for V {
                type Value = Keys;
                fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                    f.write_str("an object")
                }
                fn visit_map<A: MapAccess<'de>>(
                    self,
                    mut m: A,
                ) -> std::result::Result<Keys, A::Error> {
                    let mut keys = Vec::new();
                    while let Some(k) = m.next_key::<String>()? {
                        m.next_value::<IgnoredAny>()?;
                        keys.push(k);
                    }
                    Ok(Keys(keys))
                }
            }
            d.deserialize_map(V)
        }
    }
    #[derive(serde::Deserialize)]
    struct Info {
        features: Option<Keys>,
    }
    serde_json::from_str::<Info>(text)
        .ok()
        .and_then(|i| i.features)
        .map(|k| k.0)
        .unwrap_or_default()
}

/// Python `str.format` for LeRobot's path templates: `{name}` and `{name:03d}`.
pub(crate) fn format_template(template: &str, values: &[(&str, TemplateValue)]) -> Result<String> {
    let mut out = String::new();
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..]
            .find('}')
            .ok_or_else(|| Error::Format(format!("path template {template:?}: unclosed '{{'")))?
            + open;
        let field = &rest[open + 1..close];
        let (name, spec) = field.split_once(':').unwrap_or((field, ""));
        let value = values
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, v)| v)
            .ok_or_else(|| {
                Error::Format(format!(
                    "path template {template:?}: unknown field {{{name}}}"
                ))
            })?;
        match value {
            TemplateValue::Str(s) => out.push_str(s),
            TemplateValue::Int(i) => {
                let width: usize = spec
                    .trim_end_matches('d')
                    .trim_start_matches('0')
                    .parse()
                    .unwrap_or(0);
                out.push_str(&format!("{i:0width$}"));
            }
        }
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

pub(crate) enum TemplateValue<'a> {
    Str(&'a str),
    Int(i64),
}

pub(super) fn feature_dim(info: &Value, info_path: &Path, key: &str) -> Result<usize> {
    let Some(f) = info["features"].get(key) else {
        return Ok(0);
    };
    let shape = f["shape"].as_array().ok_or_else(|| {
        fmt_err(
            info_path,
            format!("features.{key}.shape is missing or not a list"),
        )
    })?;
    shape.iter().try_fold(1usize, |acc, d| {
        d.as_u64().map(|d| acc * d as usize).ok_or_else(|| {
            fmt_err(
                info_path,
                format!("features.{key}.shape has a non-integer {d}"),
            )
        })
    })
}

/// An image/video feature holding depth: one channel, or lerobot's `video.is_depth_map`.
pub(super) fn is_depth_feature(f: &Value) -> bool {
    matches!(f["dtype"].as_str(), Some("image" | "video"))
        && (f["shape"]
            .as_array()
            .and_then(|s| s.last())
            .and_then(Value::as_u64)
            == Some(1)
            || f["info"]["video.is_depth_map"].as_bool() == Some(true))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates() {
        let s = format_template(
            "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            &[
                ("video_key", TemplateValue::Str("observation.images.image")),
                ("chunk_index", TemplateValue::Int(2)),
                ("file_index", TemplateValue::Int(17)),
            ],
        )
        .unwrap();
        assert_eq!(s, "videos/observation.images.image/chunk-002/file-017.mp4");
        let s = format_template(
            "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            &[
                ("episode_chunk", TemplateValue::Int(0)),
                ("episode_index", TemplateValue::Int(42)),
            ],
        )
        .unwrap();
        assert_eq!(s, "data/chunk-000/episode_000042.parquet");
        assert!(format_template("{nope}", &[]).is_err());
    }

    #[test]
    fn feature_key_order() {
        let keys = feature_order(
            r#"{"fps": 10, "features": {"z": {"a": 1}, "a": [1, {"b": 2}], "m": null}}"#,
        );
        assert_eq!(keys, ["z", "a", "m"]);
    }
}
