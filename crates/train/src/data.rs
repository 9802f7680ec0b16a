//! From a LeRobot dataset to training batches: the sampler's (episode, anchor) draws become
//! π0 inputs (openpi preprocessing), clipped + normalized state and action chunks (made relative
//! to the state first when configured), the geometry memory of the same frames (no gradient,
//! memoised per frame), their quality score and the weak gate label of their instruction.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};
use strata_data::sampler::{SamplerConfig, TemperatureConfig};
use strata_data::stats::ClipNorm;
use strata_data::LeRobotDataset;
use strata_models::pi0::{Pi0Config, Pi0Inputs};
use strata_models::processing::{
    pad_to_dim, preprocess_cameras, resize_with_pad_u8, CameraFrames, DeltaActions,
    ProcessingRecord, PromptTokenizer, DEFAULT_MAX_TOKEN_LEN,
};
use strata_vla::config::StrataConfig;
use strata_vla::expert::GeometryExpert;

use crate::episodes::Episodes;
use crate::forward::Batch;
use crate::labels::WeakLabeler;
use crate::memory::FrameMemories;
use crate::{Error, Result};

/// Sizes the dataset's decoded-segment LRU to `budget_mib` of frames (one frame decoded to
/// learn their size), never below the dataset's own default of 4 segments per camera.
pub(crate) fn size_frame_cache(
    ds: &LeRobotDataset,
    train: &[usize],
    budget_mib: usize,
) -> Result<()> {
    let cameras = ds.camera_keys().len();
    let (Some(&first), true) = (train.first(), cameras > 0) else {
        return Ok(());
    };
    let frame = ds.image(first, &ds.camera_keys()[0], 0)?;
    let lens: Vec<usize> = train.iter().map(|&e| ds.episodes()[e].length).collect();
    let mean_len = lens.iter().sum::<usize>() as f64 / lens.len() as f64;
    let segment_bytes = (mean_len * frame.data.len() as f64).max(1.0);
    let fits = (budget_mib as f64 * (1 << 20) as f64 / segment_bytes) as usize;
    ds.set_cache_segments(fits.min(ds.num_episodes() * cameras).max(4 * cameras));
    Ok(())
}

/// What to read and how to draw from it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DataConfig {
    pub sampler: SamplerConfig,
    /// Dataset camera keys for π0's slots (base, left wrist, right wrist), in that order;
    /// default: the dataset's cameras in `info.json` order.
    pub cameras: Option<Vec<String>>,
    /// Optional JSON `{episode_index: {"suite", "category", "scene"}}` for the suite and
    /// category samplers (LeRobot episodes carry no suite or scene). An episode whose
    /// instruction is one of the 40 standard LIBERO ones gets its suite without it
    /// (`strata_data::libero_tasks`).
    pub episode_meta: Option<PathBuf>,
    /// Dev anchors every `dev_stride` frames of each dev episode, at most `max_dev_samples`.
    pub dev_stride: usize,
    pub max_dev_samples: usize,
    /// Geometry memories kept in memory (frames repeat across epochs; VGGT is frozen).
    pub memory_cache_entries: usize,
    /// Decoded camera frames kept in memory, MiB: the dataset's LRU of (episode, camera)
    /// segments is sized to hold this much, so random anchors over a dataset that fits are
    /// decoded once instead of once per visit.
    pub frame_cache_mib: usize,
    pub max_token_len: usize,
    /// Train on delta actions in the first N dims (openpi `DeltaActions`, see
    /// `strata_models::processing::DeltaActions`): targets `a[..N] - state[..N]` before
    /// normalization, and the action stats fitted on such chunks. `strata train --profile`
    /// sets it from the robot profile; 0 = absolute actions.
    pub delta_action_dims: usize,
    /// Frames for the geometry expert go through openpi-client's `resize_with_pad` to N×N
    /// first: at serving the expert sees what the client sends, which openpi's LIBERO client
    /// resizes so (224); None feeds the recorded frames as they are.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub geometry_resize: Option<usize>,
}

impl Default for DataConfig {
    fn default() -> Self {
        Self {
            sampler: SamplerConfig::InstructionTemperature(TemperatureConfig::default()),
            cameras: None,
            episode_meta: None,
            dev_stride: 5,
            max_dev_samples: 256,
            memory_cache_entries: 4096,
            frame_cache_mib: 2048,
            max_token_len: DEFAULT_MAX_TOKEN_LEN,
            delta_action_dims: 0,
            geometry_resize: None,
        }
    }
}

/// A dataset prepared for one model.
pub struct TrainData<'a> {
    episodes: Episodes,
    pub state_norm: ClipNorm,
    pub action_norm: ClipNorm,
    tokenizer: PromptTokenizer,
    /// Dataset camera index per π0 slot.
    slots: [Option<usize>; 3],
    geometry_slots: Vec<usize>,
    memories: FrameMemories<'a>,
    resolution: usize,
    max_state_dim: usize,
    horizon: usize,
    delta: Option<DeltaActions>,
    cfg: DataConfig,
}

/// Delta targets of every real (not padded) chunk entry of `episodes`: `a_{t+k} - s_t` on the
/// mask, as openpi's norm stats see them (`compute_norm_stats.py` runs the data transforms,
/// `DeltaActions` included) and lerobot's `compute_relative_action_stats` computes them.
fn delta_action_rows(
    ds: &LeRobotDataset,
    episodes: &[usize],
    horizon: usize,
    delta: &DeltaActions,
) -> Result<Vec<f32>> {
    let ad = ds.action_dim();
    let mut out = Vec::new();
    for &ep in episodes {
        let len = ds.episodes()[ep].length;
        for t in 0..len {
            let state = ds.state(ep, t)?;
            let (chunk, pad) = ds.action_chunk(ep, t, horizon)?;
            for (a, _) in chunk.iter().zip(&pad).filter(|(_, &p)| !p) {
                let start = out.len();
                out.extend_from_slice(a);
                delta.to_delta(&mut out[start..], ad, state)?;
            }
        }
    }
    Ok(out)
}

/// The geometry expert of a run with geometry disabled (`strata train --no-geometry`, the
/// baseline): nothing reads its memory (the adapters are not called), so it needs no VGGT and
/// gives a one-token zero memory of width `dim` (the adapters' width, for the shapes).
#[derive(Debug, Clone, Copy)]
pub struct NoGeometry {
    pub dim: usize,
}

impl GeometryExpert for NoGeometry {
    fn encode_views(&self, _views: &[Tensor]) -> strata_models::Result<Tensor> {
        Ok(Tensor::zeros((1, 1, self.dim), DType::F32, &Device::Cpu)?)
    }

    fn dim(&self) -> usize {
        self.dim
    }
}

impl<'a> TrainData<'a> {
    pub fn new(
        dataset: &Path,
        cfg: &DataConfig,
        pi0: &Pi0Config,
        strata: &StrataConfig,
        tokenizer: &Path,
        expert: &'a dyn GeometryExpert,
        labeler: WeakLabeler,
    ) -> Result<Self> {
        let episodes = Episodes::open(dataset, cfg, labeler)?;
        let ds = episodes.dataset();
        if ds.state_dim() > pi0.max_state_dim || ds.action_dim() > pi0.max_action_dim {
            return Err(Error::Config(format!(
                "{}: state {} / action {} dims exceed the model's max {} / {}",
                dataset.display(),
                ds.state_dim(),
                ds.action_dim(),
                pi0.max_state_dim,
                pi0.max_action_dim
            )));
        }
        let keys = cfg
            .cameras
            .clone()
            .unwrap_or_else(|| ds.camera_keys().to_vec());
        if keys.is_empty() || keys.len() > 3 {
            return Err(Error::Config(format!(
                "{}: {} cameras {keys:?}; π0 takes 1 to 3 (set data.cameras)",
                dataset.display(),
                keys.len()
            )));
        }
        let mut slots = [None; 3];
        for (slot, key) in keys.iter().enumerate() {
            let i = ds
                .camera_keys()
                .iter()
                .position(|k| k == key)
                .ok_or_else(|| {
                    Error::Config(format!(
                        "camera {key:?} is not in {} (it has {:?})",
                        dataset.display(),
                        ds.camera_keys()
                    ))
                })?;
            slots[slot] = Some(i);
        }
        let geometry_slots: Vec<usize> = match &strata.geometry_cameras {
            Some(list) => list.clone(),
            None => (0..3).filter(|&s| slots[s].is_some()).collect(),
        };
        if let Some(&bad) = geometry_slots
            .iter()
            .find(|&&s| s >= 3 || slots[s].is_none())
        {
            return Err(Error::Config(format!(
                "geometry camera slot {bad} has no dataset camera (slots: {keys:?})"
            )));
        }
        let geometry_keys: Vec<String> = geometry_slots.iter().map(|&s| keys[s].clone()).collect();
        let memories = FrameMemories::new(
            ds,
            dataset,
            expert,
            &geometry_keys,
            cfg.memory_cache_entries,
            strata.router.tau_q,
        )?;
        let train = episodes.train_episodes().to_vec();
        let state_norm = ClipNorm::fit(&ds.state_rows(&train))?;
        let delta = match cfg.delta_action_dims {
            0 => None,
            n if n <= ds.action_dim() && n <= ds.state_dim() => Some(DeltaActions::first(n)),
            n => {
                let (a, st) = (ds.action_dim(), ds.state_dim());
                return Err(Error::Config(format!(
                    "{}: delta_action_dims {n} exceeds the action ({a}) or state ({st}) dims",
                    dataset.display()
                )));
            }
        };
        let action_norm = match &delta {
            None => ClipNorm::fit(&ds.action_rows(&train)),
            Some(d) => {
                let rows = delta_action_rows(ds, &train, pi0.chunk_size, d)?;
                ClipNorm::fit(&rows.chunks(ds.action_dim()).collect::<Vec<_>>())
            }
        }?;
        let tokenizer = PromptTokenizer::from_file(tokenizer, cfg.max_token_len)?;
        size_frame_cache(ds, &train, cfg.frame_cache_mib)?;
        Ok(Self {
            episodes,
            state_norm,
            action_norm,
            tokenizer,
            slots,
            geometry_slots,
            memories,
            resolution: pi0.vision.image_size,
            max_state_dim: pi0.max_state_dim,
            horizon: pi0.chunk_size,
            delta,
            cfg: cfg.clone(),
        })
    }

    /// What serving must know about this pipeline (written into every checkpoint).
    pub fn processing_record(&self) -> ProcessingRecord {
        ProcessingRecord {
            delta_action_dims: self.cfg.delta_action_dims,
            max_token_len: self.tokenizer.max_len(),
            // `ClipNorm::apply` clips every state to the training q01 / q99.
            state_clip: true,
            camera_resolution: self.camera_resolution(),
        }
    }

    /// (height, width) shared by the cameras π0's slots read (from `meta/info.json`'s feature
    /// shapes, `[height, width, channels]` or ordered by their `names`), None when they differ.
    fn camera_resolution(&self) -> Option<[usize; 2]> {
        let info = self.episodes.dataset().info();
        let mut sizes = self.slots.iter().flatten().map(|&i| {
            let f = &info["features"][&self.episodes.dataset().camera_keys()[i]];
            let dims: Vec<usize> = f["shape"]
                .as_array()?
                .iter()
                .map(|d| d.as_u64().map(|d| d as usize))
                .collect::<Option<_>>()?;
            let names: Vec<&str> = f["names"]
                .as_array()
                .map(|n| n.iter().filter_map(|n| n.as_str()).collect())
                .unwrap_or_default();
            let at = |name: &str, default: usize| {
                names.iter().position(|n| *n == name).unwrap_or(default)
            };
            Some([*dims.get(at("height", 0))?, *dims.get(at("width", 1))?])
        });
        let first = sizes.next()??;
        sizes.all(|s| s == Some(first)).then_some(first)
    }

    /// The dataset, its sampler and split, and the weak labels.
    pub fn episodes(&self) -> &Episodes {
        &self.episodes
    }

    pub fn action_dim(&self) -> usize {
        self.episodes.dataset().action_dim()
    }

    /// The batch of `items` (episode position, anchor frame).
    pub fn batch(&self, items: &[(usize, usize)]) -> Result<Batch> {
        // Assembled on the host (decoding, resizing, normalization), as a PyTorch DataLoader
        // does; the loop moves it to the model's device (`Batch::to_device`). The geometry
        // memory stays where the expert computed it.
        let dev = Device::Cpu;
        let b = items.len();
        if b == 0 {
            return Err(Error::Input("empty batch".into()));
        }
        let ad = self.episodes.dataset().action_dim();
        let mut slot_images: [Vec<Tensor>; 3] = Default::default();
        let mut slot_masks: [Vec<u8>; 3] = Default::default();
        let (mut tokens, mut tmasks) = (Vec::new(), Vec::new());
        let (mut states, mut actions, mut pads) = (Vec::new(), Vec::new(), Vec::new());
        let (mut memories, mut qualities) = (Vec::new(), Vec::new());
        let (mut labels, mut labelled) = (Vec::new(), Vec::new());
        for &(ep, t) in items {
            let images = self.episodes.dataset().images(ep, t)?;
            let frame = |slot: usize| -> Result<Option<Tensor>> {
                self.slots[slot]
                    .map(|i| {
                        let im = &images[i];
                        Tensor::from_slice(&im.data, (im.height, im.width, 3), &dev)
                    })
                    .transpose()
                    .map_err(Error::from)
            };
            let frames = CameraFrames {
                base_0_rgb: frame(0)?,
                left_wrist_0_rgb: frame(1)?,
                right_wrist_0_rgb: frame(2)?,
            };
            let views = || -> strata_models::Result<Vec<Tensor>> {
                frames
                    .slots()
                    .iter()
                    .enumerate()
                    .filter(|(s, _)| self.geometry_slots.contains(s))
                    .filter_map(|(_, (_, f))| f.cloned())
                    .map(|f| match self.cfg.geometry_resize {
                        // The frames as an openpi client sends them, so as the served geometry
                        // expert sees them (issue 15).
                        Some(n) => resize_with_pad_u8(&f, n),
                        None => Ok(f),
                    })
                    .collect()
            };
            let pre = preprocess_cameras(&frames, (self.resolution, self.resolution))?;
            for s in 0..3 {
                slot_images[s].push(pre.images.narrow(0, s, 1)?);
                slot_masks[s].push(pre.masks[s] as u8);
            }
            let task = self.episodes.dataset().task(ep, t)?.to_string();
            let tok = self.tokenizer.tokenize(&task)?;
            tokens.extend(tok.tokens.iter().copied());
            tmasks.extend(tok.mask.iter().map(|&m| m as u8));
            let raw_state = self.episodes.dataset().state(ep, t)?;
            let state = self.state_norm.apply(raw_state)?;
            states.extend(pad_to_dim(&state, self.max_state_dim)?);
            let (chunk, pad) = self.episodes.dataset().action_chunk(ep, t, self.horizon)?;
            for mut a in chunk {
                // openpi's order: DeltaActions on the raw values, then Normalize.
                if let Some(d) = &self.delta {
                    d.to_delta(&mut a, ad, raw_state)?;
                }
                actions.extend(self.action_norm.apply(&a)?);
            }
            pads.extend(pad.iter().map(|&p| p as u8 as f32));
            let (memory, quality) = self.memories.get(self.episodes.dataset(), (ep, t), views)?;
            memories.push(memory);
            qualities.push(quality);
            let y = self.episodes.label(&task);
            labels.push(y.unwrap_or(0.0));
            labelled.push(y.is_some() as u8 as f32);
        }
        let l = tokens.len() / b;
        let inputs = Pi0Inputs {
            images: slot_images
                .iter()
                .map(|v| Tensor::cat(v, 0))
                .collect::<candle_core::Result<_>>()?,
            image_masks: slot_masks
                .iter()
                .map(|m| Tensor::from_slice(m, b, &dev))
                .collect::<candle_core::Result<_>>()?,
            lang_tokens: Tensor::from_vec(tokens, (b, l), &dev)?,
            lang_masks: Tensor::from_vec(tmasks, (b, l), &dev)?,
            state: Tensor::from_vec(states, (b, self.max_state_dim), &dev)?,
        };
        Ok(Batch {
            inputs,
            actions: Tensor::from_vec(actions, (b, self.horizon, ad), &dev)?,
            action_pad: Tensor::from_vec(pads, (b, self.horizon), &dev)?,
            memory: Tensor::cat(&memories, 0)?.to_dtype(DType::F32)?,
            quality: Tensor::cat(&qualities, 0)?,
            gate_label: Tensor::from_vec(labels, b, &dev)?,
            gate_labelled: Tensor::from_vec(labelled, b, &dev)?,
        })
    }
}
