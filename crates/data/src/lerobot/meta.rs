//! LeRobot metadata files (codebase v3.0 and v2.1): reading `meta/info.json` (its `features` in
//! file order, their shapes, which are depth maps) and the JSON Lines files of v2.1 (`meta/*.jsonl`,
//! also accepted for v3.0 tasks), and expanding the `data_path` / `video_path` templates.
//!
//! The templates are Python `str.format` strings, as lerobot's `datasets/utils.py` writes them:
//! v3.0 `data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet`, v2.1
//! `data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet`.

use std::path::Path;

use serde_json::Value;

use crate::{Error, Result};

/// The state feature (`shape` gives its size; absent: size 0).
pub(super) const STATE: &str = "observation.state";
/// The action feature (`shape` gives its size; absent: size 0).
pub(super) const ACTION: &str = "action";

/// Where a camera feature's frames are stored: mp4 (`dtype` `video`) or parquet (`image`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum CameraKind {
    Video,
    Image,
}

/// An RGB camera feature (depth maps are not cameras).
#[derive(Debug, Clone)]
pub(super) struct Camera {
    pub(super) key: String,
    pub(super) kind: CameraKind,
}

/// What `meta/info.json` says about the dataset, checked: the version, the frame rate, the
/// cameras and depth features in file order, the vector sizes and the path templates.
pub(super) struct InfoJson {
    /// The file as read (kept whole: [`super::LeRobotDataset::info`]).
    pub(super) info: Value,
    pub(super) version: String,
    /// Codebase v3.0 (else v2.1).
    pub(super) v3: bool,
    pub(super) fps: f64,
    pub(super) cameras: Vec<Camera>,
    pub(super) depth_keys: Vec<String>,
    pub(super) state_dim: usize,
    pub(super) action_dim: usize,
    /// v2.1's episodes per chunk folder (default 1000).
    pub(super) chunks_size: i64,
    pub(super) data_tpl: String,
    pub(super) video_tpl: Option<String>,
}

impl InfoJson {
    /// Reads `info_path` (a dataset's `meta/info.json`) and checks the keys the reader needs, in
    /// the order a reader meets them.
    pub(super) fn read(info_path: &Path) -> Result<Self> {
        if !info_path.is_file() {
            return Err(Error::format(
                info_path,
                "missing: not a LeRobot dataset root (expected meta/info.json)",
            ));
        }
        let (text, info) = read_json_text(info_path)?;
        let (version, v3) = codebase_version(&info, info_path)?;
        let fps = info["fps"].as_f64().filter(|f| *f > 0.0).ok_or_else(|| {
            Error::format(
                info_path,
                format!("fps is missing or not positive: {}", info["fps"]),
            )
        })?;
        let (depth_keys, cameras) = image_features(&info, &text, info_path)?;
        let state_dim = feature_dim(&info, info_path, STATE)?;
        let action_dim = feature_dim(&info, info_path, ACTION)?;
        let chunks_size = info["chunks_size"].as_u64().unwrap_or(1000).max(1) as i64;
        let data_tpl = info["data_path"]
            .as_str()
            .ok_or_else(|| Error::format(info_path, "no data_path template"))?
            .to_string();
        let video_tpl = info["video_path"].as_str().map(str::to_string);
        if cameras.iter().any(|c| c.kind == CameraKind::Video) && video_tpl.is_none() {
            return Err(Error::format(
                info_path,
                "video features but no video_path template",
            ));
        }
        Ok(InfoJson {
            info,
            version,
            v3,
            fps,
            cameras,
            depth_keys,
            state_dim,
            action_dim,
            chunks_size,
            data_tpl,
            video_tpl,
        })
    }
}

/// `codebase_version` and whether it is v3.0: v3.0 and v2.1 are read, older versions are
/// refused with the lerobot converter that upgrades them.
fn codebase_version(info: &Value, info_path: &Path) -> Result<(String, bool)> {
    let version = info["codebase_version"]
        .as_str()
        .ok_or_else(|| Error::format(info_path, "no codebase_version string"))?
        .to_string();
    let v3 = match version.as_str() {
        "v3.0" => true,
        "v2.1" => false,
        v if v.starts_with("v2.0") || v.starts_with("v1.") => {
            return Err(Error::format(
                info_path,
                format!(
                    "codebase_version {v:?} is not supported (v3.0 and v2.1 are); convert it with lerobot's \
                     convert_dataset_v20_to_v21 (and v21_to_v30)"
                ),
            ))
        }
        v => {
            return Err(Error::format(
                info_path,
                format!("unknown codebase_version {v:?} (v3.0 and v2.1 are supported)"),
            ))
        }
    };
    Ok((version, v3))
}

/// The depth-map features and the RGB cameras, each in info.json's order (`text` is the file,
/// whose key order serde_json's sorted map loses). Depth maps are not RGB camera views
/// (`LeRobotDataset::episode_depths` reads them).
fn image_features(
    info: &Value,
    text: &str,
    info_path: &Path,
) -> Result<(Vec<String>, Vec<Camera>)> {
    let features = info["features"]
        .as_object()
        .ok_or_else(|| Error::format(info_path, "no features object"))?;
    let mut order = feature_order(text);
    if order.len() != features.len() {
        order = features.keys().cloned().collect();
    }
    let depth_keys: Vec<String> = order
        .iter()
        .filter(|k| is_depth_feature(&features[k.as_str()]))
        .cloned()
        .collect();
    let cameras: Vec<Camera> = order
        .iter()
        .filter(|k| !is_depth_feature(&features[k.as_str()]))
        .filter_map(|k| match features[k]["dtype"].as_str() {
            Some("video") => Some(Camera {
                key: k.clone(),
                kind: CameraKind::Video,
            }),
            Some("image") => Some(Camera {
                key: k.clone(),
                kind: CameraKind::Image,
            }),
            _ => None,
        })
        .collect();
    Ok((depth_keys, cameras))
}

/// `meta/stats.json` when the dataset has one.
pub(super) fn read_stats(root: &Path) -> Result<Option<Value>> {
    let stats_path = root.join("meta/stats.json");
    if !stats_path.is_file() {
        return Ok(None);
    }
    Ok(Some(read_json(&stats_path)?))
}

pub(super) fn read_json(path: &Path) -> Result<Value> {
    Ok(read_json_text(path)?.1)
}

/// A JSON file's text (for [`feature_order`]) and value.
fn read_json_text(path: &Path) -> Result<(String, Value)> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let value = serde_json::from_str(&text)
        .map_err(|e| Error::format(path, format!("invalid JSON: {e}")))?;
    Ok((text, value))
}

pub(super) fn read_jsonl(path: &Path) -> Result<Vec<Value>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l)
                .map_err(|e| Error::format(path, format!("line {}: invalid JSON: {e}", i + 1)))
        })
        .collect()
}

/// The keys of info.json's `features` object in file order (serde_json's map is sorted).
fn feature_order(text: &str) -> Vec<String> {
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

/// The fields a v2.1 path template may name for episode `index` of chunk `chunk`
/// (`index / chunks_size`) and camera `video_key`; `chunk_index` and `file_index` are given too
/// (the chunk and the episode), so v3.0-style templates format as well.
pub(crate) fn v21_template_values(
    chunk: i64,
    index: i64,
    video_key: &str,
) -> [(&'static str, TemplateValue<'_>); 5] {
    [
        ("episode_chunk", TemplateValue::Int(chunk)),
        ("chunk_index", TemplateValue::Int(chunk)),
        ("episode_index", TemplateValue::Int(index)),
        ("file_index", TemplateValue::Int(index)),
        ("video_key", TemplateValue::Str(video_key)),
    ]
}

fn feature_dim(info: &Value, info_path: &Path, key: &str) -> Result<usize> {
    let Some(f) = info["features"].get(key) else {
        return Ok(0);
    };
    let shape = f["shape"].as_array().ok_or_else(|| {
        Error::format(
            info_path,
            format!("features.{key}.shape is missing or not a list"),
        )
    })?;
    shape.iter().try_fold(1usize, |acc, d| {
        d.as_u64().map(|d| acc * d as usize).ok_or_else(|| {
            Error::format(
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
