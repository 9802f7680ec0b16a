//! Flow matching's training-time draws for π0: the time and the noise.

use candle_core::{Device, Tensor};

use crate::Result;

/// The training-time draws of flow matching (lerobot `PI0Pytorch.sample_time` / `sample_noise`):
/// t = Beta(1.5, 1)·0.999 + 0.001 (biased toward the noisy end, never exactly 0) and N(0, 1)
/// noise, from a seeded generator so runs are reproducible.
#[derive(Debug, Clone)]
pub struct FlowMatchingSampler {
    rng: crate::rng::SplitMix64,
}

impl FlowMatchingSampler {
    pub const BETA_ALPHA: f64 = 1.5;
    pub const SCALE: f64 = 0.999;
    pub const OFFSET: f64 = 0.001;

    pub fn new(seed: u64) -> Self {
        Self {
            rng: crate::rng::SplitMix64::new(seed),
        }
    }

    /// The generator state: `FlowMatchingSampler::new(s.state())` continues exactly where `s`
    /// is (a resumed training run draws the same noise and times).
    pub fn state(&self) -> u64 {
        self.rng.state()
    }

    /// `[b]` times in [0.001, 1].
    pub fn time(&mut self, b: usize, device: &Device) -> Result<Tensor> {
        let t: Vec<f32> = (0..b)
            .map(|_| (self.rng.beta_a1(Self::BETA_ALPHA) * Self::SCALE + Self::OFFSET) as f32)
            .collect();
        Ok(Tensor::from_vec(t, b, device)?)
    }

    /// `[b]` times uniform in [0.001, 1]: the StrataVLA paper's τ ~ U(0, 1) (§Method), kept
    /// off 0 as π0's draw is.
    pub fn uniform_time(&mut self, b: usize, device: &Device) -> Result<Tensor> {
        let t: Vec<f32> = (0..b)
            .map(|_| (self.rng.uniform() * Self::SCALE + Self::OFFSET) as f32)
            .collect();
        Ok(Tensor::from_vec(t, b, device)?)
    }

    /// Standard normal noise of `shape` (e.g. `[B, chunk, max_action_dim]`).
    pub fn noise(&mut self, shape: &[usize], device: &Device) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| self.rng.normal() as f32).collect();
        Ok(Tensor::from_vec(v, shape, device)?)
    }
}
