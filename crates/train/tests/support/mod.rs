//! The tiny StrataVLA both training test files use: π0 tiny (the golden fixture's sizes) + one
//! adapter after layer 0 + router, widths shrunk to match.

#![allow(dead_code)]

#[path = "../../../../tests/support/tiny.rs"]
mod tiny;

use candle_core::{DType, Device, Tensor};
use strata_models::pi0::{Pi0, Pi0Config};
use strata_train::params::ParamStore;
use strata_vla::config::StrataConfig;
use strata_vla::random::init_strata_tensors;

pub fn strata_cfg(geometry_dim: usize) -> StrataConfig {
    let mut c = StrataConfig::new(64, 2, geometry_dim);
    c.layers = vec![0];
    c.adapter.interaction_dim = 16;
    c.adapter.num_heads = 2;
    c.router.router_hidden = 8;
    c
}

pub fn pi0_cfg(max_dim: usize) -> Pi0Config {
    let mut cfg = tiny::pi0_tiny_config();
    cfg.max_state_dim = max_dim;
    cfg.max_action_dim = max_dim;
    cfg
}

/// Random π0 weights (N(0, std²)) + adapters at the paper's init (`zero_up`: W_up = 0).
pub fn store(
    pi0: Pi0Config,
    strata: StrataConfig,
    std: f32,
    zero_up: bool,
    seed: u64,
) -> ParamStore {
    let mut t = strata_models::checkpoint::random_tensors(
        &Pi0::used_params(&pi0).unwrap(),
        std,
        seed,
        DType::F32,
        &Device::Cpu,
    )
    .unwrap();
    t.extend(init_strata_tensors(&strata, seed + 1, zero_up).unwrap());
    ParamStore::new(t, pi0, strata).unwrap()
}

pub fn bits(t: &Tensor) -> Vec<u32> {
    t.flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .into_iter()
        .map(f32::to_bits)
        .collect()
}

/// The synthetic task's dataset (`DIR/data`, `episodes` × `length` frames, seed `seed`) and its
/// word-level `DIR/tokenizer.json`: the oracle geometry of width `geo_dim` and the tokenizer path.
pub fn synthetic_dataset(
    dir: &std::path::Path,
    episodes: usize,
    length: usize,
    seed: u64,
    geo_dim: usize,
) -> (strata_train::synthetic::OracleGeometry, std::path::PathBuf) {
    use strata_train::synthetic::{write_dataset, SyntheticSpec, INSTRUCTION};
    let spec = SyntheticSpec {
        episodes,
        length,
        size: 32,
        seed,
    };
    let oracle = write_dataset(&dir.join("data"), &spec, geo_dim).unwrap();
    let tok = dir.join("tokenizer.json");
    std::fs::write(
        &tok,
        strata_vla::random::word_level_tokenizer_json(INSTRUCTION, 300).unwrap(),
    )
    .unwrap();
    (oracle, tok)
}

/// The synthetic dataset in `dir` (see [`synthetic_dataset`]) as training data for the tiny
/// π0 (max dim 4) with `strata`'s geometry settings, uniform sampling, no dev split, `resize`
/// as `geometry_resize`, and `expert`.
pub fn uniform_data<'a>(
    dir: &std::path::Path,
    tok: &std::path::Path,
    strata: &StrataConfig,
    resize: Option<usize>,
    expert: &'a dyn strata_vla::GeometryExpert,
) -> strata_train::data::TrainData<'a> {
    use strata_data::sampler::{SamplerConfig, UniformConfig};
    use strata_train::data::DataConfig;
    let cfg = DataConfig {
        sampler: SamplerConfig::Uniform(UniformConfig::default()),
        geometry_resize: resize,
        ..DataConfig::default()
    };
    strata_train::data::TrainData::new(
        &dir.join("data"),
        &cfg,
        &pi0_cfg(4),
        strata,
        tok,
        expert,
        strata_train::labels::WeakLabeler::new(None),
    )
    .unwrap()
}
