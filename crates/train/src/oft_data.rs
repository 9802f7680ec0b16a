//! OFT training batches from a LeRobot dataset: what OFT's RLDS pipeline and finetune.py's
//! collator make of each sample (moojink/openvla-oft `prismatic/vla/datasets`,
//! `prismatic/util/data_utils.py`), from the frames, state, action chunk and task strata's
//! LeRobot reader gives.
//!
//! Per sample: the two cameras as the backbones see them at serving (`policy_image`: resize,
//! then the center crop; OFT trains with random crops of the same area, strata with the center
//! one, so training and serving see the same frames); the state through `normalize_proprio`;
//! the next `NUM_ACTIONS_CHUNK` actions (past the episode's end the last one repeats, as OFT's
//! `chunk_act_obs` clamps), the gripper in OFT's convention, BOUNDS_Q99-normalized; the prompt
//! and action tokens of `training_tokens`; the geometry memory of the same frames.
//!
//! Statistics come from the training episodes (`np.quantile` 0.01 / 0.99, LIBERO's mask: every
//! action dim but the gripper), and travel with the checkpoint as `dataset_statistics.json`.

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use strata_data::lerobot::LeRobotDataset;
use strata_models::oft::{
    pixel_values, policy_image, right_pad, training_tokens, OftConfig, OftInputs, OftNormStats,
    OftPromptTokenizer,
};
use strata_models::processing::resize_with_pad_u8;
use strata_vla::expert::GeometryExpert;
use strata_vla::policy::choose_cameras;
use strata_vla::StrataConfig;

use crate::data::{size_frame_cache, DataConfig};
use crate::episodes::Episodes;
use crate::labels::WeakLabeler;
use crate::memory::FrameMemories;
use crate::oft::OftBatch;
use crate::{Error, Result};

/// How the dataset stores the gripper action (the last action dim).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GripperConvention {
    /// The environment's signed command, as openpi's LIBERO LeRobot datasets hold it (−1 open,
    /// +1 close). OFT's LIBERO data holds 1 = open, 0 = close (what `normalize_gripper_action`
    /// and `invert_gripper_action` undo at serving), so training maps `g ↦ (1 − g)/2`.
    Signed,
    /// Already OFT's `[0, 1]`, 1 = open.
    OftUnit,
}

impl GripperConvention {
    fn to_oft(self, g: f32) -> f32 {
        match self {
            GripperConvention::Signed => (1.0 - g) / 2.0,
            GripperConvention::OftUnit => g,
        }
    }
}

/// One dataset prepared for an OFT model.
pub struct OftData<'a> {
    episodes: Episodes,
    cfg: OftConfig,
    stats: OftNormStats,
    tokenizer: OftPromptTokenizer,
    /// Dataset camera index per OFT image (third-person, wrist).
    cameras: Vec<usize>,
    /// The OFT images the geometry expert reads (`StrataConfig::geometry_cameras`).
    geometry_images: Vec<usize>,
    memories: FrameMemories<'a>,
    gripper: GripperConvention,
    /// `DataConfig::geometry_resize`.
    geometry_resize: Option<usize>,
}

impl<'a> OftData<'a> {
    /// `cfg.cameras`: the dataset features of OFT's images in order (third-person, wrist;
    /// default the dataset's cameras in `info.json` order); the sampler and its train / dev
    /// split from `cfg.sampler`, statistics from the training episodes; `expert` gives the
    /// geometry memory of the policy's images (`NoGeometry` with geometry disabled).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        dataset: &Path,
        cfg: &DataConfig,
        oft: &OftConfig,
        strata: &StrataConfig,
        tokenizer: &Path,
        expert: &'a dyn GeometryExpert,
        labeler: WeakLabeler,
        gripper: GripperConvention,
    ) -> Result<Self> {
        check_data_config(cfg)?;
        let episodes = Episodes::open(dataset, cfg, labeler)?;
        let ds = episodes.dataset();
        let a = &oft.action;
        let named = |what: String| Error::Input(format!("{}: {what}", dataset.display()));
        if ds.action_dim() != a.action_dim {
            return Err(named(format!(
                "the dataset's actions have {} dims, the OFT model {}",
                ds.action_dim(),
                a.action_dim
            )));
        }
        if a.use_proprio && ds.state_dim() != a.proprio_dim {
            return Err(named(format!(
                "the dataset's state has {} dims, the OFT model's proprio {}",
                ds.state_dim(),
                a.proprio_dim
            )));
        }
        let keys = cfg
            .cameras
            .clone()
            .unwrap_or_else(|| ds.camera_keys().to_vec());
        if keys.len() != a.num_images_in_input {
            return Err(named(format!(
                "cameras {keys:?}: the OFT model takes {} images (set data.cameras)",
                a.num_images_in_input
            )));
        }
        let cameras = keys
            .iter()
            .map(|k| {
                ds.camera_keys().iter().position(|c| c == k).ok_or_else(|| {
                    named(format!("no camera {k:?} (cameras: {:?})", ds.camera_keys()))
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let geometry_images = choose_cameras(strata, &vec![true; keys.len()])?;
        let geometry_keys: Vec<String> = geometry_images.iter().map(|&i| keys[i].clone()).collect();
        let memories = FrameMemories::new(
            ds,
            dataset,
            expert,
            &geometry_keys,
            cfg.memory_cache_entries,
            strata.router.tau_q,
        )?;
        let train = episodes.train_episodes().to_vec();
        let stats = fit_stats(ds, oft, gripper, &train, &dataset_key(dataset))?;
        size_frame_cache(ds, &train, cfg.frame_cache_mib)?;
        Ok(Self {
            tokenizer: OftPromptTokenizer::from_file(tokenizer)?,
            episodes,
            cfg: oft.clone(),
            stats,
            cameras,
            geometry_images,
            memories,
            gripper,
            geometry_resize: cfg.geometry_resize,
        })
    }

    /// The dataset, its sampler and split, and the weak labels.
    pub fn episodes(&self) -> &Episodes {
        &self.episodes
    }

    /// The statistics the batches are normalized with (write them beside the checkpoint).
    pub fn stats(&self) -> &OftNormStats {
        &self.stats
    }

    /// The batch of `(episode, frame)` items, assembled on the host.
    pub fn batch(&self, items: &[(usize, usize)]) -> Result<OftBatch> {
        if items.is_empty() {
            return Err(Error::Input("empty batch".into()));
        }
        let dev = Device::Cpu;
        let mut samples = Vec::with_capacity(items.len());
        for &(ep, t) in items {
            samples.push(self.sample(ep, t)?);
        }
        let b = samples.len();
        let rows: Vec<(Vec<u32>, Vec<i64>)> = samples
            .iter_mut()
            .map(|s| (std::mem::take(&mut s.ids), std::mem::take(&mut s.labels)))
            .collect();
        let (input_ids, attention_mask, labels) = right_pad(&rows, self.cfg.pad_token_id(), &dev)?;
        let cat = |f: fn(&Sample) -> &Tensor| -> Result<Tensor> {
            Ok(Tensor::cat(&samples.iter().map(f).collect::<Vec<_>>(), 0)?)
        };
        let proprio = if self.cfg.action.use_proprio {
            Some(cat(|s| &s.proprio)?)
        } else {
            None
        };
        let (chunk, dim) = (
            self.cfg.action.num_actions_chunk,
            self.cfg.action.action_dim,
        );
        let actions: Vec<f32> = samples.iter().flat_map(|s| s.actions.clone()).collect();
        let labels_gate: Vec<f32> = samples.iter().map(|s| s.gate.unwrap_or(0.0)).collect();
        let labelled: Vec<f32> = samples
            .iter()
            .map(|s| f32::from(s.gate.is_some() as u8))
            .collect();
        Ok(OftBatch {
            inputs: OftInputs {
                pixel_values: cat(|s| &s.pixel_values)?,
                input_ids,
                attention_mask,
                proprio,
            },
            labels,
            actions: Tensor::from_vec(actions, (b, chunk, dim), &dev)?,
            memory: cat(|s| &s.memory)?,
            quality: cat(|s| &s.quality)?,
            gate_label: Tensor::from_vec(labels_gate, b, &dev)?,
            gate_labelled: Tensor::from_vec(labelled, b, &dev)?,
        })
    }

    fn sample(&self, ep: usize, t: usize) -> Result<Sample> {
        let dev = Device::Cpu;
        let size = self.cfg.featurizer.img_size;
        let images = self.episodes.dataset().images(ep, t)?;
        let frames = self
            .cameras
            .iter()
            .map(|&i| {
                let im = &images[i];
                Ok(Tensor::from_slice(
                    &im.data,
                    (im.height, im.width, 3),
                    &dev,
                )?)
            })
            .collect::<Result<Vec<_>>>()?;
        let views = frames
            .iter()
            .map(|f| Ok(policy_image(f, size)?))
            .collect::<Result<Vec<_>>>()?;
        let pixel_values = pixel_values(&Tensor::stack(&views, 0)?.unsqueeze(0)?)?;
        let proprio = if self.cfg.action.use_proprio {
            let raw: Vec<f64> = self
                .episodes
                .dataset()
                .state(ep, t)?
                .iter()
                .map(|&x| x as f64)
                .collect();
            let p: Vec<f32> = self
                .stats
                .normalize_proprio(&raw)?
                .into_iter()
                .map(|x| x as f32)
                .collect();
            Tensor::from_vec(p, (1, self.cfg.action.proprio_dim), &dev)?
        } else {
            Tensor::zeros((1, 1), DType::F32, &dev)?
        };
        let (chunk, _) =
            self.episodes
                .dataset()
                .action_chunk(ep, t, self.cfg.action.num_actions_chunk)?;
        let raw: Vec<f64> = chunk
            .iter()
            .flat_map(|a| oft_action(a, self.gripper))
            .map(|x| x as f64)
            .collect();
        let actions: Vec<f32> = self
            .stats
            .normalize_actions(&raw)?
            .into_iter()
            .map(|x| x as f32)
            .collect();
        let task = self.episodes.dataset().task(ep, t)?;
        let prompt = self.tokenizer.ids(task)?;
        let (ids, labels) = training_tokens(&prompt, &actions);
        // Paper line 284: "the same frames are independently resized to the 3D expert's input
        // resolution" — the expert sees the frames, not the policy's cropped images; as the
        // client sends them when `geometry_resize` says so (openpi's resize_with_pad), since
        // `StrataOft` at serving gets the frames as received.
        let (memory, quality) = self.memories.get(self.episodes.dataset(), (ep, t), || {
            self.geometry_images
                .iter()
                .map(|&i| match self.geometry_resize {
                    Some(n) => resize_with_pad_u8(&frames[i], n),
                    None => Ok(frames[i].clone()),
                })
                .collect()
        })?;
        Ok(Sample {
            pixel_values,
            proprio,
            actions,
            ids,
            labels,
            memory,
            quality,
            gate: self.episodes.label(task),
        })
    }
}

/// Refuses the π0 data setting OFT's pipeline has no counterpart for.
fn check_data_config(cfg: &DataConfig) -> Result<()> {
    if cfg.delta_action_dims != 0 {
        return Err(Error::Config(format!(
            "data.delta_action_dims {}: OFT trains absolute actions (delta actions are openpi's \
             π0 convention; leave --profile out for OFT)",
            cfg.delta_action_dims
        )));
    }
    Ok(())
}

/// BOUNDS_Q99 statistics of the training episodes, under `key` in dataset_statistics.json
/// (LIBERO's mask: every action dim but the gripper).
fn fit_stats(
    ds: &LeRobotDataset,
    cfg: &OftConfig,
    gripper: GripperConvention,
    episodes: &[usize],
    key: &str,
) -> Result<OftNormStats> {
    let a = &cfg.action;
    let actions: Vec<Vec<f32>> = ds
        .action_rows(episodes)
        .into_iter()
        .map(|r| oft_action(r, gripper))
        .collect();
    let rows: Vec<&[f32]> = actions.iter().map(Vec::as_slice).collect();
    let mut mask = vec![true; a.action_dim];
    if let Some(g) = mask.last_mut() {
        *g = false;
    }
    let states = ds.state_rows(episodes);
    Ok(OftNormStats::from_rows(
        key,
        &rows,
        Some(mask),
        a.use_proprio.then_some(states.as_slice()),
    )?)
}

/// The dataset's name in dataset_statistics.json (OFT's `unnorm_key`): its folder name.
fn dataset_key(dataset: &Path) -> String {
    dataset
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .filter(|n| !n.is_empty())
        .unwrap_or_else(|| "strata_lerobot".into())
}

/// One dataset action row in OFT's convention (the gripper, the last dim, converted).
fn oft_action(row: &[f32], gripper: GripperConvention) -> Vec<f32> {
    let mut a = row.to_vec();
    if let Some(g) = a.last_mut() {
        *g = gripper.to_oft(*g);
    }
    a
}

struct Sample {
    pixel_values: Tensor,
    proprio: Tensor,
    actions: Vec<f32>,
    ids: Vec<u32>,
    labels: Vec<i64>,
    memory: Tensor,
    quality: Tensor,
    gate: Option<f32>,
}
