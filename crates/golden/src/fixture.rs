//! Reading one fixture pair and interpreting its json (outputs, aliases, tolerances, config).

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context};
use candle_core::{Device, Tensor};
use serde_json::Value;
use strata_models::checkpoint::TensorInfo;

/// One reference output: the tensor, and the bound it must meet (0 = exact).
#[derive(Debug, Clone)]
pub struct Expected {
    /// Name without the `output.` prefix.
    pub name: String,
    pub tensor: Tensor,
    pub tolerance: f64,
}

/// A loaded fixture.
#[derive(Debug)]
pub struct Fixture {
    pub name: String,
    pub json_path: PathBuf,
    pub meta: Value,
    tensors: HashMap<String, Tensor>,
}

impl Fixture {
    /// Loads `<dir>/<name>.json` and the safetensors file it names (default `<name>.safetensors`).
    pub fn load(dir: &Path, name: &str) -> anyhow::Result<Self> {
        let json_path = dir.join(format!("{name}.json"));
        let text = std::fs::read_to_string(&json_path)
            .with_context(|| format!("reading {}", json_path.display()))?;
        let meta: Value = serde_json::from_str(&text)
            .with_context(|| format!("parsing {}", json_path.display()))?;
        let file = meta
            .get("file")
            .and_then(Value::as_str)
            .map(str::to_string)
            .unwrap_or_else(|| format!("{name}.safetensors"));
        let st_path = dir.join(&file);
        let tensors = candle_core::safetensors::load(&st_path, &Device::Cpu)
            .map_err(|e| anyhow!("reading {}: {e}", st_path.display()))?;
        Ok(Self {
            name: name.to_string(),
            json_path,
            meta,
            tensors,
        })
    }

    /// The json's `config` object.
    pub fn config(&self) -> anyhow::Result<&Value> {
        self.meta
            .get("config")
            .filter(|c| c.is_object())
            .ok_or_else(|| anyhow!("{} has no \"config\" object", self.json_path.display()))
    }

    /// `input.<name>`.
    pub fn input(&self, name: &str) -> anyhow::Result<&Tensor> {
        self.tensors
            .get(&format!("input.{name}"))
            .ok_or_else(|| anyhow!("fixture {} has no tensor input.{name}", self.name))
    }

    /// Every tensor that is neither `input.*` nor `output.*`: the weights.
    pub fn weights(&self) -> HashMap<String, Tensor> {
        self.tensors
            .iter()
            .filter(|(k, _)| !k.starts_with("input.") && !k.starts_with("output."))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect()
    }

    /// Shapes and dtypes of the weights, for checking against a model's parameter set.
    pub fn weight_infos(&self) -> Vec<(String, TensorInfo)> {
        self.weights()
            .into_iter()
            .map(|(k, t)| {
                let info = TensorInfo {
                    shape: t.dims().to_vec(),
                    dtype: t.dtype(),
                };
                (k, info)
            })
            .collect()
    }

    /// Tolerance for output `name`: `tolerance` may be a number, or an object with per-output
    /// entries and a `float32` default. Integer (mask) outputs are always exact.
    fn tolerance(&self, name: &str, tensor: &Tensor) -> anyhow::Result<f64> {
        if !tensor.dtype().is_float() {
            return Ok(0.0);
        }
        let tol = self.meta.get("tolerance");
        let value = match tol {
            Some(Value::Number(n)) => n.as_f64(),
            Some(Value::Object(o)) => o
                .get(name)
                .and_then(Value::as_f64)
                .or_else(|| o.get("float32").and_then(Value::as_f64)),
            _ => None,
        };
        match value {
            Some(v) if v.is_finite() && v >= 0.0 => Ok(v),
            _ => bail!(
                "{} gives no usable tolerance for float output {name} (want \"tolerance\": number or {{\"float32\": number}})",
                self.json_path.display()
            ),
        }
    }

    /// Every expected output: all `output.*` tensors, plus the json's `outputs` entries, where an
    /// entry with a `key` must exist and one with `alias_of` compares against the aliased tensor.
    pub fn expected(&self) -> anyhow::Result<Vec<Expected>> {
        let mut out: BTreeMap<String, Tensor> = self
            .tensors
            .iter()
            .filter_map(|(k, v)| {
                k.strip_prefix("output.")
                    .map(|n| (n.to_string(), v.clone()))
            })
            .collect();
        if let Some(listed) = self.meta.get("outputs") {
            let listed = listed
                .as_object()
                .ok_or_else(|| anyhow!("\"outputs\" is not an object"))?;
            let aliases = self.meta.get("aliases").and_then(Value::as_object);
            for (name, desc) in listed {
                let alias = desc.get("alias_of").and_then(Value::as_str).or_else(|| {
                    aliases
                        .and_then(|a| a.get(&format!("output.{name}")))
                        .and_then(Value::as_str)
                });
                let key = match (desc.get("key").and_then(Value::as_str), alias) {
                    (Some(k), _) => k.to_string(),
                    (None, Some(a)) => a.to_string(),
                    (None, None) => bail!("output {name} has neither \"key\" nor \"alias_of\""),
                };
                let t = self.tensors.get(&key).ok_or_else(|| {
                    anyhow!("output {name}: tensor {key} is missing from the safetensors file")
                })?;
                if let Some(shape) = desc.get("shape").and_then(Value::as_array) {
                    let shape: Vec<usize> = shape
                        .iter()
                        .map(|d| d.as_u64().map(|d| d as usize))
                        .collect::<Option<_>>()
                        .ok_or_else(|| anyhow!("output {name}: bad shape in json"))?;
                    if shape != t.dims() {
                        bail!(
                            "output {name}: json says shape {shape:?}, file holds {:?}",
                            t.dims()
                        );
                    }
                }
                out.insert(name.clone(), t.clone());
            }
        }
        if out.is_empty() {
            bail!("fixture {} holds no output.* tensor", self.name);
        }
        out.into_iter()
            .map(|(name, tensor)| {
                let tolerance = self.tolerance(&name, &tensor)?;
                Ok(Expected {
                    name,
                    tensor,
                    tolerance,
                })
            })
            .collect()
    }
}
