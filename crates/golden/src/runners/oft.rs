//! The `oft_` runner: OpenVLA-OFT's training forward (`run_forward_pass`) and
//! `predict_action` on the fixture's inputs, with every intermediate the fixture stores.

use std::collections::BTreeMap;

use anyhow::{anyhow, Context};
use candle_core::{DType, Tensor};
use serde_json::Value;
use strata_models::oft::{LlamaConfig, Oft, OftActionConfig, OftConfig, OftNormStats, VitConfig};

use candle_nn::VarBuilder;
use strata_models::checkpoint::check_tensors;

use super::{bool_of, f64_of, input, usize_of};
use crate::{Fixture, RunOptions};

/// `config.vision_backbone` entries are named with a description (`"featurizer (DINOv2, …)"`):
/// the one whose name is `key` or starts with `key ` .
fn backbone<'a>(vision: &'a Value, key: &str) -> anyhow::Result<(&'a Value, String)> {
    let obj = vision
        .as_object()
        .ok_or_else(|| anyhow!("config.vision_backbone is not an object"))?;
    obj.iter()
        .find(|(k, _)| *k == key || k.starts_with(&format!("{key} ")))
        .map(|(k, v)| (v, format!("vision_backbone.{k}")))
        .ok_or_else(|| anyhow!("config.vision_backbone has no {key:?} entry"))
}

fn vit_of(obj: &Value, path: &str) -> anyhow::Result<VitConfig> {
    let prefix = usize_of(obj, path, "reg_tokens")?;
    Ok(VitConfig {
        embed_dim: usize_of(obj, path, "embed_dim")?,
        depth: usize_of(obj, path, "depth")?,
        num_heads: usize_of(obj, path, "num_heads")?,
        mlp_hidden: usize_of(obj, path, "mlp_hidden")?,
        patch_size: usize_of(obj, path, "patch_size")?,
        img_size: usize_of(obj, path, "img_size")?,
        class_token: bool_of(obj, path, "class_token")?,
        reg_tokens: prefix,
        layer_scale: bool_of(obj, path, "layer_scale")?,
        attn_pool: obj.get("global_pool").and_then(Value::as_str) == Some("map"),
        layer_norm_eps: f64_of(obj, path, "layer_norm_eps")?,
    })
}

/// The OFT config of an `oft_*` fixture json (`config.oft`, `config.vision_backbone`,
/// `config.llm`, `config.action_head`).
pub fn oft_config(config: &Value) -> anyhow::Result<OftConfig> {
    let section = |name: &str| {
        config
            .get(name)
            .ok_or_else(|| anyhow!("config.{name} is missing"))
    };
    let (o, vision, llm) = (
        section("oft")?,
        section("vision_backbone")?,
        section("llm")?,
    );
    let (dino, dino_path) = backbone(vision, "featurizer")?;
    let (siglip, siglip_path) = backbone(vision, "fused_featurizer")?;
    let text_config: LlamaConfig =
        serde_json::from_value(llm.clone()).context("reading config.llm as a LlamaConfig")?;
    let blocks = config
        .pointer("/action_head/model")
        .and_then(Value::as_str)
        .and_then(|s| {
            let rest = &s[s.find("num_blocks=")? + 11..];
            rest[..rest.find(|c: char| !c.is_ascii_digit())?]
                .parse()
                .ok()
        })
        .unwrap_or(2);
    let cfg = OftConfig {
        featurizer: vit_of(dino, &dino_path)?,
        fused_featurizer: vit_of(siglip, &siglip_path)?,
        text_config,
        action: OftActionConfig {
            num_actions_chunk: usize_of(o, "oft", "NUM_ACTIONS_CHUNK")?,
            action_dim: usize_of(o, "oft", "ACTION_DIM")?,
            proprio_dim: usize_of(o, "oft", "PROPRIO_DIM")?,
            num_images_in_input: usize_of(o, "oft", "num_images_in_input")?,
            use_proprio: bool_of(o, "oft", "use_proprio")?,
            num_head_blocks: blocks,
        },
    };
    cfg.validate()?;
    Ok(cfg)
}

/// The fixture's dataset statistics (`config.normalization.dataset_statistics`, key
/// `config.oft.unnorm_key`).
fn norm_stats(config: &Value, cfg: &OftConfig) -> anyhow::Result<OftNormStats> {
    let stats = config
        .pointer("/normalization/dataset_statistics")
        .ok_or_else(|| anyhow!("config.normalization.dataset_statistics is missing"))?;
    let key = config.pointer("/oft/unnorm_key").and_then(Value::as_str);
    let proprio = cfg.action.use_proprio.then_some(cfg.action.proprio_dim);
    Ok(OftNormStats::from_json(
        &stats.to_string(),
        key,
        cfg.action.action_dim,
        proprio,
    )?)
}

/// A `[rows, dim]` f64 table as an f32 tensor of `shape`.
fn f32_tensor(values: Vec<f64>, shape: &[usize]) -> anyhow::Result<Tensor> {
    let v: Vec<f32> = values.into_iter().map(|x| x as f32).collect();
    Ok(Tensor::from_vec(v, shape, &candle_core::Device::Cpu)?)
}

/// The `oft_` runner: the checked model, then `normalize_proprio`, the training forward and
/// `predict_action`, each adding its outputs.
pub(super) fn run_oft(fx: &Fixture, opts: &RunOptions) -> anyhow::Result<BTreeMap<String, Tensor>> {
    let cfg = oft_config(fx.config()?).context("reading the fixture config")?;
    let stats = norm_stats(fx.config()?, &cfg)?;
    let model = checked_model(fx, opts, &cfg)?;
    let mut m = BTreeMap::new();
    let proprio = normalized_proprio(fx, opts, &stats, &mut m)?;
    let pixel_values = input(fx, opts, "pixel_values")?;
    training_forward(fx, opts, &model, &stats, &pixel_values, &mut m)?;
    predict(fx, &model, &stats, &pixel_values, &proprio, &mut m)?;
    Ok(m)
}

/// OFT from the fixture weights, after checking they are the whole official key set (the
/// tensors OFT never reads included, `Oft::unused_params`).
fn checked_model(fx: &Fixture, opts: &RunOptions, cfg: &OftConfig) -> anyhow::Result<Oft> {
    let infos = fx.weight_infos();
    check_tensors(
        &fx.json_path.display().to_string(),
        infos.iter().map(|(n, i)| (n.as_str(), i.clone())),
        &Oft::param_spec(cfg)?,
        "",
        &[],
    )?;
    let vb = VarBuilder::from_tensors(fx.weights(), opts.dtype, &opts.device);
    Ok(Oft::new(cfg, vb)?)
}

/// `normalize_proprio` of `input.proprio_raw` (the inference path's input); returns it on the
/// run's device.
fn normalized_proprio(
    fx: &Fixture,
    opts: &RunOptions,
    stats: &OftNormStats,
    m: &mut BTreeMap<String, Tensor>,
) -> anyhow::Result<Tensor> {
    let raw = fx
        .input("proprio_raw")?
        .to_dtype(DType::F64)?
        .to_vec2::<f64>()?;
    let normalized: Vec<Vec<f64>> = raw
        .iter()
        .map(|row| stats.normalize_proprio(row))
        .collect::<Result<_, _>>()?;
    let dim = raw.first().map_or(0, Vec::len);
    let t = f32_tensor(normalized.concat(), &[raw.len(), dim])?;
    m.insert("normalized_proprio".into(), t.clone());
    Ok(t.to_device(&opts.device)?.to_dtype(opts.dtype)?)
}

/// finetune.py's `run_forward_pass` on the fixture's training inputs, with every intermediate.
fn training_forward(
    fx: &Fixture,
    opts: &RunOptions,
    model: &Oft,
    stats: &OftNormStats,
    pixel_values: &Tensor,
    m: &mut BTreeMap<String, Tensor>,
) -> anyhow::Result<()> {
    let inputs = strata_models::oft::OftInputs {
        pixel_values: pixel_values.clone(),
        input_ids: fx.input("input_ids")?.to_device(&opts.device)?,
        attention_mask: fx.input("attention_mask")?.to_device(&opts.device)?,
        proprio: Some(input(fx, opts, "proprio")?),
    };
    let labels = fx.input("labels")?.to_device(&opts.device)?;
    let out = model.forward(&inputs, &labels, None)?;
    let losses = model.l1_losses(&out.normalized_actions, &input(fx, opts, "actions")?)?;
    let e = &out.embedded;
    let mut put = |k: &str, t: &Tensor| m.insert(k.into(), t.clone());
    put("dino_patches", &out.vision.dino);
    put("siglip_patches", &out.vision.siglip);
    put("vision_backbone_output", &out.vision.fused);
    put("projector_output", &e.projected_patches);
    if let Some(t) = &e.proprio_token {
        put("proprio_projector_output", t);
    }
    put("multimodal_embeddings", &e.embeds);
    put("multimodal_attention_mask", &e.attention_mask);
    put("last_hidden_states", &out.last_hidden);
    put("action_positions_mask", &out.action_positions);
    put("actions_hidden_states", &out.actions_hidden);
    put("predicted_actions", &out.normalized_actions);
    put("loss", &losses.loss.reshape(1)?);
    put("curr_action_l1_loss", &losses.curr_action.reshape(1)?);
    put("next_actions_l1_loss", &losses.next_actions.reshape(1)?);
    put(
        "unnormalized_actions",
        &unnormalize(stats, &out.normalized_actions)?,
    );
    Ok(())
}

/// `predict_action`, one prompt per element (its own length), on the normalized proprio.
fn predict(
    fx: &Fixture,
    model: &Oft,
    stats: &OftNormStats,
    pixel_values: &Tensor,
    proprio: &Tensor,
    m: &mut BTreeMap<String, Tensor>,
) -> anyhow::Result<()> {
    let ids = fx
        .input("predict_input_ids")?
        .to_dtype(DType::I64)?
        .to_vec2::<i64>()?;
    let lens = fx
        .input("predict_prompt_len")?
        .to_dtype(DType::I64)?
        .to_vec1::<i64>()?;
    let prompts: Vec<Vec<u32>> = ids
        .iter()
        .zip(&lens)
        .map(|(row, &n)| row[..n as usize].iter().map(|&t| t as u32).collect())
        .collect();
    let pred = model.predict_action(&prompts, pixel_values, Some(proprio), None)?;
    m.insert(
        "predict_actions_hidden_states".into(),
        pred.actions_hidden.clone(),
    );
    m.insert(
        "predict_normalized_actions".into(),
        pred.normalized_actions.clone(),
    );
    m.insert(
        "predict_actions".into(),
        unnormalize(stats, &pred.normalized_actions)?,
    );
    Ok(())
}

/// `_unnormalize_actions` of f32 normalized actions `[B, chunk, A]`, in f64, stored as f32.
fn unnormalize(stats: &OftNormStats, normalized: &Tensor) -> anyhow::Result<Tensor> {
    let dims = normalized.dims().to_vec();
    let flat = normalized
        .to_dtype(DType::F32)?
        .to_dtype(DType::F64)?
        .flatten_all()?
        .to_vec1::<f64>()?;
    f32_tensor(stats.unnormalize_actions(&flat)?, &dims)
}

#[cfg(test)]
mod tests {
    /// `OftConfig::tiny()` (used by tests and demos) is exactly the golden fixture's model.
    #[test]
    fn tiny_preset_is_the_fixture_config() {
        let dir = crate::repo_fixture_dir().unwrap();
        let text = std::fs::read_to_string(dir.join("oft_tiny.json")).unwrap();
        let json: serde_json::Value = serde_json::from_str(&text).unwrap();
        let cfg = super::oft_config(&json["config"]).unwrap();
        assert_eq!(cfg, strata_models::oft::OftConfig::tiny());
    }
}
