//! Robot profiles: how a robot's observation keys map onto π0's camera slots, state, prompt and
//! depth, and how many action dims it takes; the `libero` preset is openpi's LIBERO example.

use serde::{Deserialize, Serialize};

/// How a robot's observation keys map onto π0's camera slots, state and prompt.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotProfile {
    pub name: String,
    /// Observation key → slot (`base_0_rgb`, `left_wrist_0_rgb`, `right_wrist_0_rgb`); slots
    /// without a key are masked.
    pub images: Vec<(String, String)>,
    pub state: String,
    pub prompt: String,
    /// Actions are truncated to this many dims.
    pub action_dim: usize,
    /// The first N action dims are predicted relative to the state (openpi's `DeltaActions`
    /// mask `make_bool_mask(N)`): training subtracts `state[..N]` from the targets before
    /// normalizing, serving adds it back after unnormalizing (`AbsoluteActions`). A checkpoint
    /// that records its own choice (`strata_processing.json` from `strata train`, or lerobot's
    /// `relative_actions_processor` step) overrides this; it applies to checkpoints that record
    /// nothing, i.e. openpi's. Default 0 (absolute actions).
    #[serde(default)]
    pub delta_action_dims: usize,
    /// Metric depth of the cameras, for a StrataVLA trained with the privileged depth geometry
    /// expert (issue 15 §2); read only when the served model's expert reads depth.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub depth: Vec<DepthKeys>,
}

/// Where one camera's depth travels in an observation: a float `[H, W]` array in metres (0 or
/// non-finite where there is no depth) and its pinhole intrinsics `[3, 3]` at that size.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DepthKeys {
    /// The camera's image key in [`RobotProfile::images`].
    pub image: String,
    pub depth: String,
    pub intrinsics: String,
}

impl RobotProfile {
    /// openpi's LIBERO example (`examples/libero/main.py`, `policies/libero_policy.py`).
    pub fn libero() -> Self {
        Self {
            name: "libero".into(),
            images: vec![
                ("observation/image".into(), "base_0_rgb".into()),
                ("observation/wrist_image".into(), "left_wrist_0_rgb".into()),
            ],
            state: "observation/state".into(),
            prompt: "prompt".into(),
            action_dim: 7,
            // openpi's `pi0_libero` / `pi0_fast_libero` train with `extra_delta_transform=True`
            // (`src/openpi/training/config.py`): `make_bool_mask(6, -1)`, the gripper absolute.
            delta_action_dims: 6,
            // strata's own keys (openpi's LIBERO client sends no depth); `strata eval libero`
            // sends them.
            depth: vec![
                DepthKeys {
                    image: "observation/image".into(),
                    depth: "observation/depth_image".into(),
                    intrinsics: "observation/depth_image_intrinsics".into(),
                },
                DepthKeys {
                    image: "observation/wrist_image".into(),
                    depth: "observation/depth_wrist_image".into(),
                    intrinsics: "observation/depth_wrist_image_intrinsics".into(),
                },
            ],
        }
    }

    /// `libero`, or a JSON file holding a profile.
    pub fn load(name_or_path: &str) -> anyhow::Result<Self> {
        if name_or_path == "libero" {
            return Ok(Self::libero());
        }
        let text = std::fs::read_to_string(name_or_path).map_err(|e| {
            anyhow::anyhow!("robot profile {name_or_path}: {e} (known: libero, or a JSON file)")
        })?;
        let p: Self = serde_json::from_str(&text)
            .map_err(|e| anyhow::anyhow!("robot profile {name_or_path}: {e}"))?;
        for (key, slot) in &p.images {
            if !strata_models::processing::IMAGE_KEYS.contains(&slot.as_str()) {
                anyhow::bail!("robot profile {name_or_path}: {key} maps to unknown slot {slot:?}");
            }
        }
        for d in &p.depth {
            if !p.images.iter().any(|(key, _)| *key == d.image) {
                anyhow::bail!(
                    "robot profile {name_or_path}: depth {:?} belongs to image {:?}, which is not \
                     one of its images",
                    d.depth,
                    d.image
                );
            }
        }
        if p.delta_action_dims > p.action_dim {
            anyhow::bail!(
                "robot profile {name_or_path}: delta_action_dims {} exceeds action_dim {}",
                p.delta_action_dims,
                p.action_dim
            );
        }
        Ok(p)
    }
}
