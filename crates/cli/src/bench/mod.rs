//! `strata bench …`: timings written as JSON (never timed assertions in tests), one file per
//! row: [`vggt`], [`pi0`] (inference and `--train`), [`oft`] (one OpenVLA-OFT chunk),
//! [`strata`] (the paper's efficiency table), [`train`] (seconds per update and the synthetic
//! geometry comparison), [`gemm`] (the roof), [`video`] (AV1 decoding); [`timing`] holds what
//! they share (medians, peak RSS, progress, JSON). Model sizes come from the named presets
//! (`Pi0Config::mid()`, `OftConfig::mid()`, `RandomStrata::mid()`, …).

use clap::{Subcommand, ValueEnum};

mod gemm;
mod oft;
mod pi0;
mod strata;
pub(crate) mod timing;
mod train;
mod vggt;
mod video;

#[derive(Subcommand)]
pub enum BenchCommand {
    /// Time the VGGT aggregator forward (random weights, random views) on the CPU.
    Vggt(vggt::VggtBench),
    /// Time π0's prefix pass and 10-step denoise, loading weights from a memory-mapped
    /// safetensors file, and report peak RSS relative to the weight bytes.
    Pi0(pi0::Pi0Bench),
    /// Time one OpenVLA-OFT action chunk (`predict_action`, random weights, mid config) on the
    /// CPU; `--weights` checks the actions against the official code's (tools/bench/torch_oft.py).
    Oft(oft::OftBench),
    /// The paper's efficiency table (mid or full size): base π0, π0 + adapters with
    /// precomputed geometry, VGGT, cache miss, cache hit, amortized over an episode.
    Strata(strata::StrataBench),
    /// Training: seconds per update at the mid config (Stage I and II), and dev loss with and
    /// without geometry on a geometry-dependent synthetic task.
    Train(train::TrainBench),
    /// AV1 decoding: frames/s of this build's decoders (rav1d ± asm, ffmpeg-next with
    /// `--features video`) and their max pixel difference from FFmpeg's rgb24 output.
    Video(video::VideoBench),
    /// f32 matrix-multiply throughput (GFLOP/s) on the shapes the models multiply: the roof the
    /// other rows are measured against.
    Gemm(gemm::GemmBench),
}

/// Model size of the π0 and StrataVLA benches.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum SizePreset {
    /// Reduced sizes that run on a laptop CPU.
    Mid,
    /// The official sizes (π0: So400m + gemma_2b + gemma_300m; VGGT-1B).
    Full,
}

impl std::fmt::Display for SizePreset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            SizePreset::Mid => "mid",
            SizePreset::Full => "full",
        })
    }
}

pub fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Vggt(b) => vggt::run(b),
        BenchCommand::Pi0(b) => pi0::run(b),
        BenchCommand::Oft(b) => oft::run(b),
        BenchCommand::Strata(b) => strata::run(b),
        BenchCommand::Train(b) => train::run_bench(b),
        BenchCommand::Video(b) => video::run(b),
        BenchCommand::Gemm(b) => gemm::run(b),
    }
}
