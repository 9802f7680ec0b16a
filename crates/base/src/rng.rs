//! A small seeded generator (SplitMix64) so that random weights, flow-matching noise and times
//! are reproducible from a seed on every machine and device (candle's CPU RNG cannot be seeded).

/// SplitMix64 (Steele, Lea & Flood 2014): 64-bit state, passes BigCrush, one add and three
/// xor-shift-multiplies per draw.
#[derive(Debug, Clone)]
pub struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        Self { state: seed }
    }

    /// The whole generator state: `SplitMix64::new(g.state())` continues exactly where `g` is
    /// (training checkpoints save it so that `--resume` draws the same samples).
    pub fn state(&self) -> u64 {
        self.state
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1) with 53 random bits.
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in (0, 1): safe under `ln`.
    fn uniform_open(&mut self) -> f64 {
        ((self.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    /// Standard normal (Box–Muller, one value per pair of uniforms).
    pub fn normal(&mut self) -> f64 {
        let u1 = self.uniform_open();
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    /// Beta(α, 1): the inverse CDF of `x^α` is `u^(1/α)`.
    pub fn beta_a1(&mut self, alpha: f64) -> f64 {
        self.uniform_open().powf(1.0 / alpha)
    }
}
