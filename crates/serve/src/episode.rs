//! One episode's serving state: its geometry cache and its flow-matching noise, both made anew
//! at every episode boundary (a connection opening, `{"reset": true}`, a new `episode_id`).
//!
//! π0 samples a chunk by integrating from Gaussian noise (openpi `Pi0.sample_actions`). openpi's
//! server draws that noise from one generator split on every call, so an episode's actions
//! depend on every request answered before it, other clients' included. Here each episode has
//! its own generator, seeded from `--noise-seed` and the episode's identity: the same model on the same
//! episode draws the same noise whatever else the server answers, so an evaluation repeats
//! exactly, and two models evaluated on the same episodes share their noise (common random
//! numbers, which a paired comparison of the two needs).

use strata_models::pi0::FlowMatchingSampler;
use strata_vla::GeometryCache;

use crate::msgpack::{encode, Value};
use crate::server::{new_cache, CacheSpec};

/// What a request runs with and leaves behind for the next request of its episode.
pub struct Episode {
    pub cache: GeometryCache,
    /// π0's noise (OFT regresses its actions and draws none).
    pub noise: FlowMatchingSampler,
}

/// Which episode of a connection this is.
#[derive(Debug, Clone, Copy)]
pub enum EpisodeKey<'a> {
    /// Named by the client's `episode_id` (the LIBERO client's `suite/task/trial`).
    Id(&'a Value),
    /// The n-th episode of a connection whose client names none (0 from the connection's
    /// start, one more at each `{"reset": true}`).
    Unnamed(u64),
}

impl Episode {
    pub(crate) fn new(cache: Option<CacheSpec>, seed: u64, key: EpisodeKey) -> Self {
        Self {
            cache: new_cache(cache),
            noise: FlowMatchingSampler::new(noise_seed(seed, key)),
        }
    }
}

/// The seed of an episode's noise. A connection's first unnamed episode gets `seed` itself, so a
/// client that never names or resets episodes draws what one generator seeded with `seed` draws.
pub fn noise_seed(seed: u64, key: EpisodeKey) -> u64 {
    match key {
        EpisodeKey::Unnamed(0) => seed,
        EpisodeKey::Unnamed(n) => mix(mix(seed, UNNAMED), n),
        // An id that cannot be encoded cannot have arrived in a request; hash its type then.
        EpisodeKey::Id(id) => {
            let bytes = encode(id).unwrap_or_else(|_| id.type_name().as_bytes().to_vec());
            mix(mix(seed, NAMED), fnv1a(&bytes))
        }
    }
}

/// Domain tags, so an unnamed episode and a named one never share a seed by construction.
const UNNAMED: u64 = 0x756e_6e61_6d65_6400;
const NAMED: u64 = 0x6e61_6d65_6400_0000;

/// SplitMix64's finalizer over `a` and `b` (Steele et al. 2014): a bijection of `a ^ b·φ`.
fn mix(a: u64, b: u64) -> u64 {
    let mut z = a ^ b.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// 64-bit FNV-1a of the id's msgpack bytes: stable across runs and machines.
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeds_follow_the_episode_not_the_order() {
        let id = |s: &str| Value::String(s.into());
        let (a, b) = (id("libero_spatial/0/3"), id("libero_spatial/0/4"));
        assert_eq!(noise_seed(7, EpisodeKey::Unnamed(0)), 7);
        assert_eq!(
            noise_seed(7, EpisodeKey::Id(&a)),
            noise_seed(7, EpisodeKey::Id(&a.clone()))
        );
        let seeds = [
            noise_seed(7, EpisodeKey::Id(&a)),
            noise_seed(7, EpisodeKey::Id(&b)),
            noise_seed(8, EpisodeKey::Id(&a)),
            noise_seed(7, EpisodeKey::Unnamed(1)),
            noise_seed(7, EpisodeKey::Unnamed(2)),
            noise_seed(8, EpisodeKey::Unnamed(1)),
        ];
        for (i, x) in seeds.iter().enumerate() {
            for y in &seeds[i + 1..] {
                assert_ne!(x, y, "{seeds:?}");
            }
        }
        // The integer 3 and the string "3" are different ids.
        assert_ne!(
            noise_seed(7, EpisodeKey::Id(&Value::Int(3))),
            noise_seed(7, EpisodeKey::Id(&id("3")))
        );
    }
}
