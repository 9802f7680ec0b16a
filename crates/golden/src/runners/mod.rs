//! One runner per fixture prefix: rebuild the model from the fixture's json config and weights,
//! run it on the fixture inputs, return the outputs by name (without `output.`). Weights and
//! float inputs go to [`RunOptions`]' device and dtype (the models move their own inputs; the
//! adapter and router runners move theirs here).

use std::collections::BTreeMap;

use anyhow::{anyhow, bail, Context};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use serde_json::Value;
use strata_models::checkpoint::check_tensors;
use strata_models::pi0::{GemmaConfig, Pi0, Pi0Config, Pi0Inputs, ATTENTION_MASK_VALUE};
use strata_models::siglip::SiglipVisionConfig;
use strata_models::vggt::{Aggregator, AggregatorConfig, DinoConfig};
use strata_vla::cache::{HASH_COLS, HASH_ROWS};
use strata_vla::geometry::{geometry_memory, MEMORY_STRIDE};
use strata_vla::{
    dhash, GeometryAdapter, GeometryAdapterConfig, GeometryEncoder, GeometryRouter, RouterConfig,
};

use crate::{Fixture, RunOptions};

mod oft;

/// Runs fixtures whose name starts with `prefix`.
pub struct FixtureRunner {
    pub prefix: &'static str,
    /// What is run, for reports.
    pub model: &'static str,
    /// Outputs the fixture must hold and the runner must produce.
    pub required: &'static [&'static str],
    pub run: fn(&Fixture, &RunOptions) -> anyhow::Result<BTreeMap<String, Tensor>>,
}

static RUNNERS: &[FixtureRunner] = &[
    FixtureRunner {
        prefix: "vggt_",
        model: "VGGT aggregator",
        required: &[
            "dino_x_norm_patchtokens",
            "output_list_0",
            "output_list_last",
            "geometry_memory",
        ],
        run: run_vggt,
    },
    FixtureRunner {
        prefix: "pi0_",
        model: "pi0",
        required: &[
            "prefix_embs",
            "prefix_pad_masks",
            "prefix_att_masks",
            "loss",
            "forward_v_t",
            "sample_actions",
            "sample_v_t_step0",
        ],
        run: run_pi0,
    },
    FixtureRunner {
        prefix: "oft_",
        model: "OpenVLA-OFT",
        required: &[
            "dino_patches",
            "siglip_patches",
            "vision_backbone_output",
            "projector_output",
            "multimodal_embeddings",
            "multimodal_attention_mask",
            "last_hidden_states",
            "action_positions_mask",
            "actions_hidden_states",
            "predicted_actions",
            "loss",
            "unnormalized_actions",
            "predict_actions",
        ],
        run: oft::run_oft,
    },
    FixtureRunner {
        prefix: "ga_",
        model: "Geometry Adapter",
        required: &["hidden_states"],
        run: run_ga,
    },
    FixtureRunner {
        prefix: "router_",
        model: "geometry router",
        required: &[
            "s_text",
            "p_occ",
            "p_crowd",
            "s_vis",
            "quality",
            "alpha",
            "alpha_inference",
        ],
        run: run_router,
    },
    FixtureRunner {
        prefix: "dhash_",
        model: "geometry-cache dHash",
        required: &["bits"],
        run: run_dhash,
    },
];

/// Builds a module from the fixture weights under `prefix` after checking they are exactly the
/// tensors its constructor asks for.
fn build_checked<T>(
    fx: &Fixture,
    opts: &RunOptions,
    prefix: &str,
    build: impl Fn(VarBuilder) -> strata_models::Result<T>,
) -> anyhow::Result<T> {
    let spec = strata_models::checkpoint::record_params(|vb| {
        build(vb.pp(prefix.trim_end_matches('.')))
            .map_err(|e| candle_core::Error::Msg(e.to_string()))
    })?;
    let spec = spec
        .into_iter()
        .map(|(k, v)| (k.strip_prefix(prefix).unwrap_or(&k).to_string(), v))
        .collect();
    let infos = fx.weight_infos();
    check_tensors(
        &fx.json_path.display().to_string(),
        infos.iter().map(|(n, i)| (n.as_str(), i.clone())),
        &spec,
        prefix,
        &[],
    )?;
    let vb = VarBuilder::from_tensors(fx.weights(), opts.dtype, &opts.device);
    Ok(build(vb.pp(prefix.trim_end_matches('.')))?)
}

/// A fixture input on the run's device, floats in the run's dtype.
fn input(fx: &Fixture, opts: &RunOptions, name: &str) -> anyhow::Result<Tensor> {
    let t = fx.input(name)?.to_device(&opts.device)?;
    Ok(if t.dtype().is_float() {
        t.to_dtype(opts.dtype)?
    } else {
        t
    })
}

fn run_ga(fx: &Fixture, opts: &RunOptions) -> anyhow::Result<BTreeMap<String, Tensor>> {
    let c = fx.config()?;
    let cfg = GeometryAdapterConfig {
        hidden_size: usize_of(c, "", "hidden_size")?,
        geometry_dim: usize_of(c, "", "geometry_dim")?,
        interaction_dim: usize_of(c, "", "interaction_dim")?,
        num_heads: usize_of(c, "", "num_heads")?,
        layer_norm_eps: f64_of(c, "", "layer_norm_eps")?,
    };
    let ga = build_checked(fx, opts, "geometry_adapter.", |vb| {
        GeometryAdapter::new(&cfg, vb)
    })?;
    let (out, _) = ga.forward(
        &input(fx, opts, "hidden_states")?,
        &input(fx, opts, "image_token_mask")?,
        &input(fx, opts, "geometry_memory")?,
        &input(fx, opts, "alpha")?,
    )?;
    Ok(BTreeMap::from([("hidden_states".to_string(), out)]))
}

fn run_router(fx: &Fixture, opts: &RunOptions) -> anyhow::Result<BTreeMap<String, Tensor>> {
    let c = fx.config()?;
    if let Some(act) = c.get("activation").and_then(Value::as_str) {
        if !act.starts_with("gelu (exact") {
            bail!("config.activation {act:?} is not supported (exact-erf GELU only)");
        }
    }
    let cfg = RouterConfig {
        hidden_size: usize_of(c, "", "hidden_size")?,
        router_hidden: usize_of(c, "", "router_hidden")?,
        tau_q: f64_of(c, "", "tau_q")?,
        tau_route: f64_of(c, "", "tau_route")?,
    };
    let router = build_checked(fx, opts, "geometry_router.", |vb| {
        GeometryRouter::new(&cfg, vb)
    })?;
    let visual = input(fx, opts, "visual_tokens")?;
    let (b, nv, _) = visual.dims3()?;
    let visual_mask = Tensor::ones((b, nv), DType::U8, &opts.device)?;
    // The quality score is computed from the host frames, in f32 (as StrataPolicy does).
    let quality = strata_vla::router::quality_score(fx.input("images")?)?;
    let out = router.forward(
        &input(fx, opts, "language_embeddings")?,
        &input(fx, opts, "language_mask")?,
        &visual,
        &visual_mask,
        &quality.to_device(&opts.device)?,
    )?;
    Ok(BTreeMap::from([
        ("s_text".to_string(), out.s_text),
        ("p_occ".to_string(), out.p_occ),
        ("p_crowd".to_string(), out.p_crowd),
        ("s_vis".to_string(), out.s_vis),
        ("quality".to_string(), out.quality),
        ("alpha".to_string(), out.alpha),
        ("alpha_inference".to_string(), out.alpha_inference),
    ]))
}

/// Host-side (no model weights): the same on every device and dtype.
fn run_dhash(fx: &Fixture, _: &RunOptions) -> anyhow::Result<BTreeMap<String, Tensor>> {
    let c = fx.config()?;
    let (rows, cols) = (usize_of(c, "", "hash_rows")?, usize_of(c, "", "hash_cols")?);
    if (rows, cols) != (HASH_ROWS, HASH_COLS) {
        bail!("config asks for a {rows}x{cols} hash; strata's dHash is {HASH_ROWS}x{HASH_COLS}");
    }
    let hashes = dhash(fx.input("images")?)?;
    let n = hashes.len();
    let bits: Vec<u8> = hashes
        .iter()
        .flat_map(|h| (0..64).map(move |i| ((h >> i) & 1) as u8))
        .collect();
    Ok(BTreeMap::from([(
        "bits".to_string(),
        Tensor::from_vec(bits, (n, 64), &Device::Cpu)?,
    )]))
}

pub fn runners() -> &'static [FixtureRunner] {
    RUNNERS
}

pub fn runner_for(fixture_name: &str) -> Option<&'static FixtureRunner> {
    RUNNERS.iter().find(|r| fixture_name.starts_with(r.prefix))
}

fn field<'a>(obj: &'a Value, path: &str, key: &str) -> anyhow::Result<&'a Value> {
    obj.get(key)
        .ok_or_else(|| anyhow!("config.{} is missing", dotted(path, key)))
}

/// `path.key`, or `key` at the top of the config.
fn dotted(path: &str, key: &str) -> String {
    if path.is_empty() {
        key.to_string()
    } else {
        format!("{path}.{key}")
    }
}

/// `config.<path>.<key>` converted by `get`, or an error naming the field and the wanted `kind`.
fn typed<T>(
    obj: &Value,
    path: &str,
    key: &str,
    get: impl Fn(&Value) -> Option<T>,
    kind: &str,
) -> anyhow::Result<T> {
    get(field(obj, path, key)?).ok_or_else(|| anyhow!("config.{} is not {kind}", dotted(path, key)))
}

fn usize_of(obj: &Value, path: &str, key: &str) -> anyhow::Result<usize> {
    typed(
        obj,
        path,
        key,
        |v| v.as_u64().map(|v| v as usize),
        "a non-negative integer",
    )
}

fn f64_of(obj: &Value, path: &str, key: &str) -> anyhow::Result<f64> {
    typed(obj, path, key, Value::as_f64, "a number")
}

fn bool_of(obj: &Value, path: &str, key: &str) -> anyhow::Result<bool> {
    typed(obj, path, key, Value::as_bool, "a boolean")
}

/// `eps=<number>` inside a descriptive string such as `"LayerNorm eps=1e-6 (blocks and final norm)"`.
fn eps_in(text: &str) -> Option<f64> {
    let rest = &text[text.find("eps=")? + 4..];
    let end = rest
        .find(|c: char| !(c.is_ascii_digit() || "eE.-+".contains(c)))
        .unwrap_or(rest.len());
    rest[..end].parse().ok()
}

/// The aggregator config described by a `vggt_*` fixture json (`config.aggregator`,
/// `config.dino`), which mixes numbers with prose descriptions of the official math.
pub fn vggt_config(config: &Value) -> anyhow::Result<AggregatorConfig> {
    let a = config
        .get("aggregator")
        .ok_or_else(|| anyhow!("config.aggregator is missing"))?;
    let d = config
        .get("dino")
        .ok_or_else(|| anyhow!("config.dino is missing"))?;
    let qk_norm = match field(a, "aggregator", "qk_norm")? {
        Value::Bool(b) => *b,
        Value::String(s) if s.starts_with("LayerNorm") => true,
        other => bail!(
            "config.aggregator.qk_norm: expected a boolean or a LayerNorm description, got {other}"
        ),
    };
    let aa_order = field(a, "aggregator", "aa_order")?
        .as_array()
        .and_then(|v| {
            v.iter()
                .map(|s| s.as_str().map(str::to_string))
                .collect::<Option<Vec<_>>>()
        })
        .ok_or_else(|| anyhow!("config.aggregator.aa_order is not a list of strings"))?;
    let ffn = d.get("ffn_layer").and_then(Value::as_str).unwrap_or("mlp");
    if ffn != "mlp" {
        bail!("config.dino.ffn_layer {ffn:?} is not supported (only \"mlp\")");
    }
    if d.get("qk_norm").and_then(Value::as_bool).unwrap_or(false) {
        bail!("config.dino.qk_norm = true is not supported");
    }
    if !d.get("rope").is_none_or(Value::is_null) {
        bail!("config.dino.rope is not supported");
    }
    let dino_eps = d
        .get("norm_layer")
        .and_then(Value::as_str)
        .and_then(eps_in)
        .unwrap_or(1e-6);
    let dino = DinoConfig {
        embed_dim: usize_of(d, "dino", "embed_dim")?,
        depth: usize_of(d, "dino", "depth")?,
        num_heads: usize_of(d, "dino", "num_heads")?,
        mlp_ratio: f64_of(d, "dino", "mlp_ratio")?,
        qkv_bias: bool_of(d, "dino", "qkv_bias")?,
        proj_bias: bool_of(d, "dino", "proj_bias")?,
        ffn_bias: bool_of(d, "dino", "ffn_bias")?,
        layer_norm_eps: dino_eps,
    };
    let cfg = AggregatorConfig {
        img_size: usize_of(a, "aggregator", "img_size")?,
        patch_size: usize_of(a, "aggregator", "patch_size")?,
        embed_dim: usize_of(a, "aggregator", "embed_dim")?,
        depth: usize_of(a, "aggregator", "depth")?,
        num_heads: usize_of(a, "aggregator", "num_heads")?,
        mlp_ratio: f64_of(a, "aggregator", "mlp_ratio")?,
        num_register_tokens: usize_of(a, "aggregator", "num_register_tokens")?,
        qkv_bias: bool_of(a, "aggregator", "qkv_bias")?,
        proj_bias: bool_of(a, "aggregator", "proj_bias")?,
        ffn_bias: bool_of(a, "aggregator", "ffn_bias")?,
        patch_embed: "dinov2_vitl14_reg".into(),
        aa_order,
        aa_block_size: usize_of(a, "aggregator", "aa_block_size")?,
        qk_norm,
        rope_freq: f64_of(a, "aggregator", "rope_freq")?,
        init_values: f64_of(a, "aggregator", "init_values")?,
        dino: Some(dino),
    };
    if let Some(psi) = a.get("patch_start_idx").and_then(Value::as_u64) {
        if psi as usize != cfg.patch_start_idx() {
            bail!(
                "config.aggregator.patch_start_idx {psi} disagrees with 1 + num_register_tokens = {}",
                cfg.patch_start_idx()
            );
        }
    }
    cfg.validate()?;
    Ok(cfg)
}

fn run_vggt(fx: &Fixture, opts: &RunOptions) -> anyhow::Result<BTreeMap<String, Tensor>> {
    let cfg = vggt_config(fx.config()?).context("reading the fixture config")?;
    let spec = Aggregator::param_spec(&cfg)?;
    let infos = fx.weight_infos();
    check_tensors(
        &fx.json_path.display().to_string(),
        infos.iter().map(|(n, i)| (n.as_str(), i.clone())),
        &spec,
        "aggregator.",
        &[],
    )?;
    let vb = VarBuilder::from_tensors(fx.weights(), opts.dtype, &opts.device);
    let encoder = GeometryEncoder::new(Aggregator::new(&cfg, vb.pp("aggregator"))?);
    let images = encoder.prepare(fx.input("images")?)?;
    let out = encoder
        .aggregator()
        .forward_layers(&images, &[0, cfg.depth - 1])?;
    let last = out.last().clone();
    let memory = geometry_memory(&last, out.patch_start_idx, out.grid, MEMORY_STRIDE)?;
    let mut m = BTreeMap::new();
    m.insert("dino_x_norm_patchtokens".into(), out.dino.patches.clone());
    m.insert("dino_x_norm_clstoken".into(), out.dino.cls.clone());
    m.insert("dino_x_norm_regtokens".into(), out.dino.registers.clone());
    m.insert("output_list_0".into(), out.layers[&0].clone());
    m.insert("output_list_last".into(), last);
    m.insert("geometry_memory".into(), memory);
    Ok(m)
}

fn gemma_of(obj: &Value, path: &str) -> anyhow::Result<GemmaConfig> {
    Ok(GemmaConfig {
        width: usize_of(obj, path, "width")?,
        depth: usize_of(obj, path, "depth")?,
        mlp_dim: usize_of(obj, path, "mlp_dim")?,
        num_heads: usize_of(obj, path, "num_heads")?,
        num_kv_heads: usize_of(obj, path, "num_kv_heads")?,
        head_dim: usize_of(obj, path, "head_dim")?,
    })
}

/// The π0 config described by a `pi0_*` fixture json (`config.pi0`, `config.paligemma`,
/// `config.action_expert`, `config.siglip`).
pub fn pi0_config(config: &Value) -> anyhow::Result<Pi0Config> {
    let section = |name: &str| {
        config
            .get(name)
            .ok_or_else(|| anyhow!("config.{name} is missing"))
    };
    let (p, pg, ex, sg) = (
        section("pi0")?,
        section("paligemma")?,
        section("action_expert")?,
        section("siglip")?,
    );
    for (obj, path) in [(pg, "paligemma"), (ex, "action_expert"), (sg, "siglip")] {
        if let Some(act) = obj.get("hidden_act").and_then(Value::as_str) {
            if act != "gelu_pytorch_tanh" {
                bail!("config.{path}.hidden_act {act:?} is not supported (gelu_pytorch_tanh only)");
            }
        }
    }
    let cfg = Pi0Config {
        paligemma: gemma_of(pg, "paligemma")?,
        action_expert: gemma_of(ex, "action_expert")?,
        vision: SiglipVisionConfig {
            hidden_size: usize_of(sg, "siglip", "hidden_size")?,
            intermediate_size: usize_of(sg, "siglip", "intermediate_size")?,
            num_hidden_layers: usize_of(sg, "siglip", "num_hidden_layers")?,
            num_attention_heads: usize_of(sg, "siglip", "num_attention_heads")?,
            num_channels: 3,
            image_size: usize_of(sg, "siglip", "image_size")?,
            patch_size: usize_of(sg, "siglip", "patch_size")?,
            layer_norm_eps: f64_of(sg, "siglip", "layer_norm_eps")?,
        },
        vocab_size: usize_of(pg, "paligemma", "vocab_size")?,
        chunk_size: usize_of(p, "pi0", "chunk_size")?,
        max_state_dim: usize_of(p, "pi0", "max_state_dim")?,
        max_action_dim: usize_of(p, "pi0", "max_action_dim")?,
        num_inference_steps: usize_of(p, "pi0", "num_inference_steps")?,
        min_period: f64_of(p, "pi0", "min_period")?,
        max_period: f64_of(p, "pi0", "max_period")?,
        rms_norm_eps: f64_of(pg, "paligemma", "rms_norm_eps")?,
        rope_theta: f64_of(pg, "paligemma", "rope_theta")?,
    };
    if let Some(v) = p.get("attention_mask_value").and_then(Value::as_f64) {
        if v as f32 != ATTENTION_MASK_VALUE {
            bail!(
                "config.pi0.attention_mask_value {v} differs from strata's {ATTENTION_MASK_VALUE}"
            );
        }
    }
    cfg.validate()?;
    Ok(cfg)
}

fn run_pi0(fx: &Fixture, opts: &RunOptions) -> anyhow::Result<BTreeMap<String, Tensor>> {
    let cfg = pi0_config(fx.config()?).context("reading the fixture config")?;
    let vb = VarBuilder::from_tensors(fx.weights(), opts.dtype, &opts.device);
    let model = Pi0::new(&cfg, vb)?;
    let images = fx.input("images")?;
    let masks = fx.input("img_masks")?;
    let ncam = images.dim(0)?;
    let inputs = Pi0Inputs {
        images: (0..ncam)
            .map(|i| images.get(i))
            .collect::<candle_core::Result<_>>()?,
        image_masks: (0..ncam)
            .map(|i| masks.get(i))
            .collect::<candle_core::Result<_>>()?,
        lang_tokens: fx.input("lang_tokens")?.clone(),
        lang_masks: fx.input("lang_masks")?.clone(),
        state: fx.input("state")?.clone(),
    };
    let mut m = BTreeMap::new();
    let prefix = model.embed_prefix(&inputs)?;
    m.insert("prefix_embs".into(), prefix.embs);
    m.insert("prefix_pad_masks".into(), prefix.pad_masks);
    m.insert("prefix_att_masks".into(), prefix.att_masks);
    let train = model.forward_train(
        &inputs,
        fx.input("actions")?,
        fx.input("noise")?,
        fx.input("time")?,
    )?;
    m.insert("loss".into(), train.loss);
    m.insert("forward_x_t".into(), train.x_t);
    m.insert("forward_v_t".into(), train.v_t);
    m.insert("forward_suffix_embs".into(), train.suffix.embs);
    m.insert("suffix_pad_masks".into(), train.suffix.pad_masks);
    m.insert("suffix_att_masks".into(), train.suffix.att_masks);
    let steps = fx.input("num_steps")?.flatten_all()?.to_vec1::<i64>()?;
    let steps = match steps.as_slice() {
        [n] if *n > 0 => *n as usize,
        other => bail!("input.num_steps must hold one positive integer, got {other:?}"),
    };
    let sample = model.sample_actions(&inputs, fx.input("sample_noise")?, Some(steps))?;
    m.insert("sample_actions".into(), sample.actions);
    m.insert("sample_v_t_step0".into(), sample.velocities[0].clone());
    m.insert(
        "sample_v_t_all".into(),
        Tensor::stack(&sample.velocities, 0)?,
    );
    Ok(m)
}

#[cfg(test)]
mod tests {
    use super::eps_in;

    #[test]
    fn eps_from_description() {
        assert_eq!(
            eps_in("LayerNorm eps=1e-6 (blocks and final norm)"),
            Some(1e-6)
        );
        assert_eq!(eps_in("torch.nn.LayerNorm, eps=1e-5"), Some(1e-5));
        assert_eq!(eps_in("LayerNorm"), None);
    }
}
