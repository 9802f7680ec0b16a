//! Sizes of the tiny golden fixtures, shared by the test crates that build those models by hand
//! (included with `#[path]`; the golden harness reads the same sizes from the fixture json).

use strata_models::pi0::{GemmaConfig, Pi0Config};
use strata_models::siglip::SiglipVisionConfig;

/// `pi0_tiny`: SigLIP 32×2 at 42 px, Gemma 64×2, expert 32×2, 8 heads on 1 kv head of 8,
/// vocabulary 300, chunk 4, max dims 6.
#[allow(dead_code)]
pub fn pi0_tiny_config() -> Pi0Config {
    let gemma = |width, mlp_dim| GemmaConfig {
        width,
        depth: 2,
        mlp_dim,
        num_heads: 8,
        num_kv_heads: 1,
        head_dim: 8,
    };
    Pi0Config {
        paligemma: gemma(64, 128),
        action_expert: gemma(32, 64),
        vision: SiglipVisionConfig {
            hidden_size: 32,
            intermediate_size: 64,
            num_hidden_layers: 2,
            num_attention_heads: 2,
            num_channels: 3,
            image_size: 42,
            patch_size: 14,
            layer_norm_eps: 1e-6,
        },
        vocab_size: 300,
        chunk_size: 4,
        max_state_dim: 6,
        max_action_dim: 6,
        ..Pi0Config::default()
    }
}
