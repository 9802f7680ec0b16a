//! The two-stage training loop, its checkpoints and exact resume, for any base policy
//! ([`Learner`]: π0's flow matching, OpenVLA-OFT's L1 regression).
//!
//! Run folder:
//! ```text
//! RUN/config.json            resolved TrainConfig
//! RUN/split.json             the dataset's train and dev episode indices (dev: held out)
//! RUN/metrics.jsonl          one line per update ({"kind":"train",…}) and per dev evaluation
//! RUN/loss.svg               train / dev loss curves
//! RUN/summary.json           first/last losses, best checkpoint, seconds per update
//! RUN/latest.json            the newest complete checkpoint
//! RUN/checkpoints/step_N/    model.safetensors (checkpoint names), optimizer.safetensors
//!                            (AdamW moments), trainer_state.json (stage, steps, RNG states,
//!                            best), config.json, strata_config.json, tokenizer.json,
//!                            vggt → the geometry checkpoint, and the base's statistics:
//!                            π0: norm_stats.json, strata_processing.json (delta actions,
//!                            prompt limit); OFT: dataset_statistics.json
//! RUN/best/                  the best dev-loss checkpoint within the final window
//! ```
//! Every file is written atomically and a checkpoint folder appears by one rename, so a
//! stopped run resumes from its last complete checkpoint; `--resume` then reproduces the
//! uninterrupted run's losses bit for bit on CPU (same thread count), because everything random
//! (sampling, flow noise and time, dropout masks) comes from saved generator states or the
//! seed and the update.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use strata_models::pi0::FlowMatchingSampler;
use strata_models::rng::SplitMix64;
use strata_vla::router::HeadDropout;

use crate::config::{StageConfig, TrainConfig};
use crate::data::TrainData;
use crate::forward::Gate;
use crate::gain::measure_gains;
use crate::io::{
    load_safetensors, read_json, save_safetensors, sync_dir, write_atomic, write_json_atomic,
};
use crate::labels::GainTable;
pub use crate::learner::CheckpointFiles;
use crate::learner::{ActionLoss, Learner, Objective, Pi0Learner, StepContext, StepLosses};
use crate::optim::{AdamW, Schedule, UpdateStats};
use crate::params::{Group, ParamStore, Stage};
use crate::{Error, Result};

/// Where the loop's state stands after `global_step` updates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainerState {
    pub global_step: u64,
    /// The stage the next update belongs to.
    pub stage: Stage,
    /// Updates already taken in `stage` (0: its optimizer starts fresh).
    pub stage_step: u64,
    pub sampler_rng: u64,
    pub flow_rng: u64,
    pub best: Option<BestCheckpoint>,
    pub finished: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BestCheckpoint {
    pub step: u64,
    pub dev_loss: f64,
}

#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    pub out: PathBuf,
    pub resume: bool,
    pub progress: bool,
    /// Stop (as if interrupted) after this many updates — for resume tests.
    pub stop_after: Option<u64>,
    /// Checkpoints kept besides `best/` (older ones are removed).
    pub keep_last: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub steps: u64,
    /// The base policy's objective, which the action losses below are.
    pub objective: Objective,
    /// The first and last (up to) 10 action losses of the run.
    pub first_losses: Vec<f64>,
    pub last_losses: Vec<f64>,
    pub dev_losses: Vec<(u64, f64)>,
    pub best: Option<BestCheckpoint>,
    /// Wall seconds per update of this invocation (dev evaluations and checkpoints included);
    /// `None` when it took none (a resumed finished run).
    pub seconds_per_update: Option<f64>,
    pub stopped_early: bool,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Record {
    Train {
        step: u64,
        stage: Stage,
        stage_step: u64,
        loss: f64,
        /// The native action loss, as `"flow"` (π0) or `"l1"` (OFT).
        #[serde(flatten)]
        action: ActionLoss,
        /// The router's BCE and its labelled samples; `null` and 0 with geometry disabled (λ = 0:
        /// the router is not trained).
        gate: Option<f64>,
        labelled: usize,
        gate_mode: String,
        alpha_mean: f64,
        /// Absent with geometry disabled.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        router_alpha_mean: Option<f64>,
        /// Per group the optimizer updates (with geometry disabled: backbone and action expert).
        lr: std::collections::BTreeMap<String, f64>,
        grad_norm: f64,
        clipped: bool,
        /// Trainable tensors the loss did not reach this update.
        without_grad: usize,
        seconds: f64,
    },
    Dev {
        step: u64,
        dev_loss: f64,
        samples: usize,
        in_best_window: bool,
        best: bool,
    },
    /// The gain table Stage II's labels use (RUN/gains.json), logged when Stage II starts.
    Gains {
        step: u64,
        source: GainsSource,
        tasks: usize,
    },
}

/// Where Stage II's g_k come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GainsSource {
    /// Measured on the dev split after Stage I (the paper's order).
    StageOne,
    /// A table the user gave (`--gains`), which overrides the measurement.
    User,
}

impl Record {
    fn step(&self) -> u64 {
        match self {
            Record::Train { step, .. } | Record::Dev { step, .. } | Record::Gains { step, .. } => {
                *step
            }
        }
    }
}

/// The table of g_k that labels Stage II (paper Appendix "Router Warm-up and Weak Supervision",
/// lines 869–895: "After Stage I, we additionally estimate the benefit of geometry for each
/// task", then y_gate from the prior and g_k): a user table wins; otherwise the one this run
/// measured after its Stage I (RUN/gains.json, so a resumed Stage II reuses it), or — when
/// Stage II starts now — measured on the dev split with the Stage I weights and written there.
/// No Stage I or no dev split: labels stay prior-only, with a warning.
fn stage_two_gains<L: Learner>(
    cfg: &TrainConfig,
    learner: &L,
    out: &Path,
) -> Result<Option<(GainsSource, usize)>> {
    let path = out.join("gains.json");
    let episodes = learner.episodes();
    if let Some(user) = episodes.labeler().gains() {
        write_json_atomic(&path, user)?;
        return Ok(Some((GainsSource::User, user.tasks.len())));
    }
    if path.is_file() {
        let table = GainTable::load(&path)?;
        let n = table.tasks.len();
        episodes.set_gains(table);
        return Ok(Some((GainsSource::StageOne, n)));
    }
    if cfg.stage1.steps == 0 {
        tracing::warn!("no Stage I: Stage II labels come from the instruction prior alone");
        return Ok(None);
    }
    if learner.episodes().dev_items()?.is_empty() {
        tracing::warn!(
            "the dev split is empty: g_k cannot be measured after Stage I; Stage II labels come from the instruction prior alone"
        );
        return Ok(None);
    }
    let table = measure_gains(learner, cfg.batch_size, cfg.seed)?;
    write_json_atomic(&path, &table)?;
    let n = table.tasks.len();
    episodes.set_gains(table);
    Ok(Some((GainsSource::StageOne, n)))
}

fn stage_cfg(cfg: &TrainConfig, stage: Stage) -> &StageConfig {
    match stage {
        Stage::One => &cfg.stage1,
        Stage::Two => &cfg.stage2,
    }
}

/// The gate of the next update.
fn gate_for(cfg: &TrainConfig, global_step: u64) -> Gate {
    if !cfg.geometry {
        Gate::Off
    } else if global_step < cfg.n_force {
        Gate::Forced(1.0)
    } else {
        Gate::Router
    }
}

/// Whether the optimizer updates `group`: with geometry disabled the adapters and the router
/// reach no loss and are not saved, so they are left out.
fn optimized(group: Group, geometry: bool) -> bool {
    geometry || !matches!(group, Group::Adapter | Group::Router)
}

/// `RUN/split.json`: which dataset episodes the run trains on and which it holds out (`dev`).
pub const SPLIT_FILE: &str = "split.json";

/// Trains π0 `store` on `data` per `cfg`, writing the run folder `opts.out` ([`train_with`]).
pub fn train(
    cfg: &TrainConfig,
    store: &ParamStore,
    data: &TrainData,
    files: &CheckpointFiles,
    opts: &RunOptions,
) -> Result<Summary> {
    let learner = Pi0Learner {
        store,
        data,
        files: Some(files),
    };
    train_with(cfg, &learner, opts)
}

/// Trains `learner`'s base policy and StrataVLA modules per `cfg`, writing the run folder
/// `opts.out`.
pub fn train_with<L: Learner>(
    cfg: &TrainConfig,
    learner: &L,
    opts: &RunOptions,
) -> Result<Summary> {
    check_config(cfg)?;
    learner.check(cfg)?;
    let out = &opts.out;
    std::fs::create_dir_all(out.join("checkpoints")).map_err(|e| Error::io(out, e))?;
    let metrics_path = out.join("metrics.jsonl");
    let (mut st, extended) = open_state(cfg, learner, out, &metrics_path, opts.resume)?;
    write_run_files(cfg, learner, out)?;
    let log = MetricsLog::open(metrics_path)?;
    let total = cfg.total_steps();
    let mut run = Run {
        cfg,
        learner,
        opts,
        log,
        total,
        window_start: total.saturating_sub(cfg.best_window),
        dev_items: learner.episodes().dev_items()?,
        bar: progress_bar(opts.progress, total, st.global_step),
    };
    let started = Instant::now();
    let steps_at_start = st.global_step;
    let mut stopped_early = false;
    for stage in [Stage::One, Stage::Two] {
        let steps = stage_cfg(cfg, stage).steps;
        if st.finished || steps == 0 || (stage == Stage::One && st.stage == Stage::Two) {
            continue;
        }
        if run.run_stage(&mut st, stage, extended)? {
            stopped_early = true;
            break;
        }
    }
    run.bar.finish_and_clear();
    run.write_summary(&st, started, st.global_step - steps_at_start, stopped_early)
}

/// Refuses a configuration the loop cannot run (beyond `TrainConfig::validate`).
fn check_config(cfg: &TrainConfig) -> Result<()> {
    cfg.validate()?;
    if !cfg.geometry && cfg.stage1.steps > 0 {
        return Err(Error::Config(
            "geometry disabled: Stage I (adapters + router only) has nothing to train; set stage1.steps to 0".into(),
        ));
    }
    Ok(())
}

/// The state the run starts from — a resumed run's newest checkpoint (its later metric lines
/// dropped) or a fresh state in an empty folder — and whether a finished run is being extended.
fn open_state<L: Learner>(
    cfg: &TrainConfig,
    learner: &L,
    out: &Path,
    metrics_path: &Path,
    resume: bool,
) -> Result<(TrainerState, bool)> {
    if resume {
        let mut st = resume_state(out, learner, cfg.geometry)?;
        truncate_metrics(metrics_path, st.global_step)?;
        // A finished run resumed with more updates continues: its stage's cosine schedule is
        // spread over the new length from where the run stands, and AdamW starts with fresh
        // moments (the final checkpoint keeps none): a warm restart.
        let extended = st.finished && st.global_step < cfg.total_steps();
        st.finished &= !extended;
        return Ok((st, extended));
    }
    if out.join("latest.json").exists() || newest_step_dir(out)?.is_some() {
        return Err(Error::Config(format!(
            "{} already holds a run (pass --resume to continue it, or choose another folder)",
            out.display()
        )));
    }
    std::fs::write(metrics_path, b"").map_err(|e| Error::io(metrics_path, e))?;
    Ok((fresh_state(cfg), false))
}

/// A new run's state: no updates yet, generators seeded from the run seed.
fn fresh_state(cfg: &TrainConfig) -> TrainerState {
    TrainerState {
        global_step: 0,
        stage: if cfg.stage1.steps > 0 {
            Stage::One
        } else {
            Stage::Two
        },
        stage_step: 0,
        sampler_rng: cfg.seed ^ 0x5EED_5A3F_0000_0001,
        flow_rng: cfg.seed.wrapping_add(0x0F10_3000),
        best: None,
        finished: false,
    }
}

/// Writes RUN/config.json and RUN/split.json.
fn write_run_files<L: Learner>(cfg: &TrainConfig, learner: &L, out: &Path) -> Result<()> {
    write_json_atomic(&out.join("config.json"), cfg)?;
    write_json_atomic(
        &out.join(SPLIT_FILE),
        &serde_json::json!({
            "dataset": learner.episodes().dataset().root().display().to_string(),
            "train": learner.episodes().sampler().train_episodes(),
            "dev": learner.episodes().sampler().dev_episodes(),
        }),
    )
}

/// The terminal progress bar (hidden without `--progress`), at `position` updates.
fn progress_bar(show: bool, total: u64, position: u64) -> indicatif::ProgressBar {
    if !show {
        return indicatif::ProgressBar::hidden();
    }
    let b = indicatif::ProgressBar::new(total);
    b.set_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} stage {prefix} [{bar:30}] {pos}/{len} {msg} ({eta})",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    b.set_position(position);
    b
}

/// RUN/metrics.jsonl, open for appending one record per line.
struct MetricsLog {
    path: PathBuf,
    file: std::fs::File,
}

impl MetricsLog {
    /// Opens the (existing) file for appending.
    fn open(path: PathBuf) -> Result<MetricsLog> {
        let file = std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .map_err(|e| Error::io(&path, e))?;
        Ok(MetricsLog { path, file })
    }

    /// Appends `r` as one JSON line (unsynced: checkpoints are the durable state).
    fn write(&mut self, r: &Record) -> Result<()> {
        let line = serde_json::to_string(r).map_err(Error::JsonEncode)?;
        writeln!(self.file, "{line}").map_err(|e| Error::io(&self.path, e))
    }
}

/// What every step of one run reads: its inputs, the metrics log, the dev items and the bar.
struct Run<'a, L: Learner> {
    cfg: &'a TrainConfig,
    learner: &'a L,
    opts: &'a RunOptions,
    log: MetricsLog,
    total: u64,
    /// Dev evaluations after this update may become `best/`.
    window_start: u64,
    dev_items: Vec<(usize, usize)>,
    bar: indicatif::ProgressBar,
}

/// One stage's model, optimizer, schedule and generators, as the updates advance them.
struct StageLoop<M> {
    stage: Stage,
    sc: StageConfig,
    /// In f32 the model's tensors are the variables themselves, so one build sees every
    /// update; a half-precision build holds cast copies, so it is rebuilt every update
    /// (autocast casts the weights once per forward too).
    model: M,
    model_is_current: bool,
    opt: AdamW,
    schedule: Schedule,
    rng: SplitMix64,
    flow: FlowMatchingSampler,
}

/// What one update computed, for its `train` record.
struct Update {
    gate: Gate,
    lrs: BTreeMap<Group, f64>,
    loss: StepLosses,
    stats: UpdateStats,
}

impl<L: Learner> Run<'_, L> {
    /// Runs `stage`'s remaining updates from `st`, with dev evaluations and checkpoints on their
    /// cadence; returns whether `opts.stop_after` stopped the run.
    fn run_stage(&mut self, st: &mut TrainerState, stage: Stage, extended: bool) -> Result<bool> {
        let cfg = self.cfg;
        self.bar.set_prefix(stage.label());
        if stage == Stage::Two && cfg.geometry {
            self.log_stage_two_gains(st.global_step)?;
        }
        let mut lp = self.stage_loop(stage, st, extended)?;
        let steps = lp.sc.steps;
        while st.stage_step < steps {
            let t0 = Instant::now();
            let u = self.update(&mut lp, st)?;
            let action = self.learner.objective().value(u.loss.action);
            self.log
                .write(&u.record(stage, st, action, self.cfg.geometry, t0))?;
            self.bar.set_position(st.global_step);
            self.bar
                .set_message(format!("{} {:.4}", action.key(), u.loss.action));

            let stage_done = st.stage_step == steps;
            let run_done = st.global_step == self.total;
            if st.global_step.is_multiple_of(cfg.eval_every) || run_done {
                self.evaluate(st)?;
            }
            if stage_done {
                st.stage = Stage::Two;
                st.stage_step = if stage == Stage::One {
                    0
                } else {
                    st.stage_step
                };
                st.finished = run_done;
            }
            if st.global_step.is_multiple_of(cfg.save_every) || stage_done {
                self.save_step(st, (!stage_done).then_some(&lp.opt))?;
            }
            if self.opts.stop_after == Some(st.global_step) && !run_done {
                return Ok(true);
            }
            if stage_done {
                break;
            }
        }
        Ok(false)
    }

    /// Measures or loads Stage II's gain table ([`stage_two_gains`]) and logs it once per run
    /// (a resumed Stage II has the line already).
    fn log_stage_two_gains(&mut self, step: u64) -> Result<()> {
        let Some((source, tasks)) = stage_two_gains(self.cfg, self.learner, self.out())? else {
            return Ok(());
        };
        let logged = read_metrics(&self.log.path)?
            .iter()
            .any(|r| matches!(r, Record::Gains { .. }));
        if !logged {
            self.log.write(&Record::Gains {
                step,
                source,
                tasks,
            })?;
        }
        Ok(())
    }

    /// Builds `stage`'s model and its AdamW over the trainable tensors (moments restored from
    /// the latest checkpoint mid-stage, unless a finished run is being extended), its schedule,
    /// and the generators at `st`'s saved states.
    fn stage_loop(
        &self,
        stage: Stage,
        st: &TrainerState,
        extended: bool,
    ) -> Result<StageLoop<L::Model>> {
        let (cfg, learner) = (self.cfg, self.learner);
        let sc = *stage_cfg(cfg, stage);
        let model = learner.build(stage, cfg.precision)?;
        let trainable: Vec<_> = learner
            .trainable(stage)
            .into_iter()
            .filter(|(k, _)| optimized(Group::of(k), cfg.geometry))
            .collect();
        let mut opt = AdamW::new(trainable, cfg.adamw.clone())?;
        if st.stage_step > 0 && !extended {
            let dir = latest_dir(self.out())?;
            opt.load_state(
                &load_safetensors(&dir.join("optimizer.safetensors"))?,
                st.stage_step,
            )?;
        }
        let schedule = Schedule {
            warmup: sc.warmup,
            total: sc.steps,
            min_ratio: cfg.min_lr_ratio,
        };
        Ok(StageLoop {
            stage,
            sc,
            model,
            model_is_current: true,
            opt,
            schedule,
            rng: SplitMix64::new(st.sampler_rng),
            flow: FlowMatchingSampler::new(st.flow_rng),
        })
    }

    /// One update: samples the batch, draws flow noise and time, takes AdamW's step at the
    /// scheduled learning rates and advances `st` (steps and generator states).
    fn update(&self, lp: &mut StageLoop<L::Model>, st: &mut TrainerState) -> Result<Update> {
        let (cfg, learner) = (self.cfg, self.learner);
        let items: Vec<(usize, usize)> = (0..cfg.batch_size)
            .map(|_| learner.episodes().sampler().sample(&mut lp.rng))
            .collect();
        let gate = gate_for(cfg, st.global_step);
        // Fresh masks every update, a function of the run seed and the update so a resumed
        // run draws the same ones.
        let dropout = HeadDropout {
            p: cfg.router_dropout,
            seed: cfg.seed ^ st.global_step.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0xD809,
        };
        if !lp.model_is_current {
            lp.model = learner.build(lp.stage, cfg.precision)?;
        }
        lp.model_is_current = cfg.precision.is_f32();
        let ctx = StepContext {
            gate,
            gate_weight: if cfg.geometry {
                cfg.gate_loss_weight
            } else {
                0.0
            },
            dropout: Some(dropout),
            flow: &mut lp.flow,
            flow_time: cfg.flow_time,
            gradient_checkpointing: cfg.gradient_checkpointing,
        };
        let (loss, grads) = learner.step(&lp.model, &items, ctx)?;
        let lrs = lp.sc.lr.scaled(lp.schedule.factor(st.stage_step));
        let stats = lp.opt.step(&grads, &lrs)?;
        st.stage_step += 1;
        st.global_step += 1;
        st.sampler_rng = lp.rng.state();
        st.flow_rng = lp.flow.state();
        Ok(Update {
            gate,
            lrs,
            loss,
            stats,
        })
    }

    /// The dev loss after `st.global_step` updates, logged; inside the final window a new best
    /// is recorded in `st` and saved to RUN/best/.
    fn evaluate(&mut self, st: &mut TrainerState) -> Result<()> {
        let dev = dev_loss(self.learner, &self.dev_items, self.cfg, st.global_step)?;
        let in_window = st.global_step > self.window_start;
        let mut is_best = false;
        if let (Some(dev), true) = (dev, in_window) {
            if st.best.as_ref().is_none_or(|b| dev < b.dev_loss) {
                st.best = Some(BestCheckpoint {
                    step: st.global_step,
                    dev_loss: dev,
                });
                is_best = true;
            }
        }
        if let Some(dev) = dev {
            self.log.write(&Record::Dev {
                step: st.global_step,
                dev_loss: dev,
                samples: self.dev_items.len(),
                in_best_window: in_window,
                best: is_best,
            })?;
        }
        if is_best {
            let best = self.out().join("best");
            self.save(&best, None, st)?;
        }
        Ok(())
    }

    /// Saves RUN/checkpoints/step_N (with `opt`'s moments, `None` at a stage's end), points
    /// latest.json at it, prunes older step folders and redraws loss.svg.
    fn save_step(&self, st: &TrainerState, opt: Option<&AdamW>) -> Result<()> {
        let out = self.out();
        let dir = out
            .join("checkpoints")
            .join(format!("step_{:06}", st.global_step));
        self.save(&dir, opt, st)?;
        write_json_atomic(
            &out.join("latest.json"),
            &serde_json::json!({"step": st.global_step, "path": dir.strip_prefix(out).unwrap_or(&dir)}),
        )?;
        prune_checkpoints(out, self.opts.keep_last.max(1))?;
        plot_losses(&self.log.path, &out.join("loss.svg"))
    }

    /// [`save_checkpoint`] with this run's learner.
    fn save(&self, dir: &Path, opt: Option<&AdamW>, st: &TrainerState) -> Result<()> {
        save_checkpoint(dir, self.learner, opt, st, self.cfg.geometry)
    }

    /// Redraws loss.svg and writes RUN/summary.json from the whole of metrics.jsonl (`done`:
    /// the updates this invocation took since `started`).
    fn write_summary(
        &self,
        st: &TrainerState,
        started: Instant,
        done: u64,
        stopped_early: bool,
    ) -> Result<Summary> {
        let out = self.out();
        plot_losses(&self.log.path, &out.join("loss.svg"))?;
        let records = read_metrics(&self.log.path)?;
        let losses: Vec<f64> = records
            .iter()
            .filter_map(|r| match r {
                Record::Train { action, .. } => Some(action.value()),
                _ => None,
            })
            .collect();
        let k = losses.len().min(10);
        let summary = Summary {
            steps: st.global_step,
            objective: self.learner.objective(),
            first_losses: losses[..k].to_vec(),
            last_losses: losses[losses.len() - k..].to_vec(),
            dev_losses: records
                .iter()
                .filter_map(|r| match r {
                    Record::Dev { step, dev_loss, .. } => Some((*step, *dev_loss)),
                    _ => None,
                })
                .collect(),
            best: st.best.clone(),
            seconds_per_update: (done > 0).then(|| started.elapsed().as_secs_f64() / done as f64),
            stopped_early,
        };
        write_json_atomic(&out.join("summary.json"), &summary)?;
        Ok(summary)
    }

    /// The run folder.
    fn out(&self) -> &Path {
        &self.opts.out
    }
}

impl Update {
    /// The update's `train` line for metrics.jsonl (`st` already advanced past it); without
    /// `geometry`, nothing of the untrained router or adapters.
    fn record(
        &self,
        stage: Stage,
        st: &TrainerState,
        action: ActionLoss,
        geometry: bool,
        t0: Instant,
    ) -> Record {
        let l = &self.loss;
        Record::Train {
            step: st.global_step,
            stage,
            stage_step: st.stage_step,
            loss: l.total,
            action,
            gate: l.gate.filter(|_| geometry),
            labelled: if geometry { l.labelled } else { 0 },
            gate_mode: match self.gate {
                Gate::Forced(_) => "forced",
                Gate::Router => "router",
                Gate::Off => "off",
            }
            .into(),
            alpha_mean: l.alpha_mean,
            router_alpha_mean: geometry.then_some(l.router_alpha_mean),
            lr: self
                .lrs
                .iter()
                .filter(|(&g, _)| optimized(g, geometry))
                .map(|(g, v)| (g.name().to_string(), *v))
                .collect(),
            grad_norm: self.stats.grad_norm,
            clipped: self.stats.clipped,
            without_grad: self.stats.without_grad,
            seconds: t0.elapsed().as_secs_f64(),
        }
    }
}

/// Mean per-sample dev loss of the native objective (π0: with fixed noise and times, the same
/// draws at every evaluation), through a frozen copy of the model (no graph).
pub fn dev_loss<L: Learner>(
    learner: &L,
    items: &[(usize, usize)],
    cfg: &TrainConfig,
    global_step: u64,
) -> Result<Option<f64>> {
    if items.is_empty() {
        return Ok(None);
    }
    let model = learner.build_frozen(cfg.precision)?;
    let gate = gate_for(cfg, global_step.saturating_sub(1));
    let mut flow = FlowMatchingSampler::new(cfg.seed ^ 0xDE7_0000);
    let mut sum = 0.0;
    for chunk in items.chunks(cfg.batch_size.max(1)) {
        sum += learner
            .per_sample_losses(&model, chunk, gate, &mut flow)?
            .iter()
            .sum::<f64>();
    }
    Ok(Some(sum / items.len() as f64))
}

fn latest_dir(out: &Path) -> Result<PathBuf> {
    #[derive(Deserialize)]
    struct Latest {
        path: PathBuf,
    }
    let l: Latest = read_json(&out.join("latest.json"))?;
    Ok(out.join(l.path))
}

/// The highest complete `checkpoints/step_N` folder. Folders appear by one rename, so one that
/// exists is complete; what a crash can leave is a `.step_N.tmp` being written (ignored here;
/// the next save of that step replaces it) or a `.step_N.old` renamed aside just before its
/// replacement was renamed in (put back).
fn newest_step_dir(out: &Path) -> Result<Option<PathBuf>> {
    let dir = out.join("checkpoints");
    if !dir.is_dir() {
        return Ok(None);
    }
    let mut steps = Vec::new();
    for entry in std::fs::read_dir(&dir).map_err(|e| Error::io(&dir, e))? {
        let path = entry.map_err(|e| Error::io(&dir, e))?.path();
        let name = path.file_name().map(|n| n.to_string_lossy().into_owned());
        match name.as_deref() {
            Some(n) if n.starts_with("step_") => steps.push(path),
            Some(n) if n.starts_with(".step_") && n.ends_with(".old") => {
                let back = dir.join(&n[1..n.len() - 4]);
                if !back.exists() {
                    std::fs::rename(&path, &back).map_err(|e| Error::io(&path, e))?;
                    steps.push(back);
                }
            }
            _ => {}
        }
    }
    steps.sort();
    Ok(steps
        .into_iter()
        .rev()
        .find(|p| p.join("trainer_state.json").is_file()))
}

/// The checkpoint a resumed run restarts from: the newest complete step folder (a crash
/// between a checkpoint's rename and `latest.json`'s leaves latest.json one behind, or absent
/// after the very first save), else latest.json's. latest.json is rewritten to point at it and
/// temporary files a crash left behind are removed.
fn recover_latest(out: &Path) -> Result<PathBuf> {
    let dir = match newest_step_dir(out)? {
        Some(d) => d,
        None if out.join("latest.json").is_file() => latest_dir(out)?,
        None => {
            return Err(Error::Config(format!(
                "--resume: {} has no checkpoint (no latest.json, no checkpoints/step_N)",
                out.display()
            )))
        }
    };
    let pointed = out
        .join("latest.json")
        .is_file()
        .then(|| latest_dir(out).ok())
        .flatten();
    if pointed.as_deref() != Some(dir.as_path()) {
        tracing::warn!(
            checkpoint = %dir.display(),
            "--resume: latest.json was missing or behind (a crash during a save); resuming from the newest complete checkpoint"
        );
        let step: u64 = read_json::<TrainerState>(&dir.join("trainer_state.json"))?.global_step;
        write_json_atomic(
            &out.join("latest.json"),
            &serde_json::json!({"step": step, "path": dir.strip_prefix(out).unwrap_or(&dir)}),
        )?;
    }
    for entry in std::fs::read_dir(out).map_err(|e| Error::io(out, e))? {
        let path = entry.map_err(|e| Error::io(out, e))?.path();
        let stale = path.file_name().and_then(|n| n.to_str()).is_some_and(|n| {
            n.starts_with(".latest.json.tmp-") || n.starts_with(".metrics.jsonl.tmp-")
        });
        if stale {
            std::fs::remove_file(&path).map_err(|e| Error::io(&path, e))?;
        }
    }
    Ok(dir)
}

/// Restores weights and returns the trainer state of the run's newest checkpoint (a base-only
/// one when geometry is disabled).
fn resume_state<L: Learner>(out: &Path, learner: &L, geometry: bool) -> Result<TrainerState> {
    let dir = recover_latest(out)?;
    let weights = load_safetensors(&dir.join("model.safetensors"))?;
    learner.restore(&weights, geometry)?;
    read_json(&dir.join("trainer_state.json"))
}

/// Every record of `metrics.jsonl`. With `torn_tail`, an unparsable last line is dropped (a
/// power cut mid-append leaves one: lines are appended unsynced, checkpoints are the durable
/// state); anywhere else it is an error.
fn read_metrics_with(path: &Path, torn_tail: bool) -> Result<Vec<Record>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let lines: Vec<(usize, &str)> = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .collect();
    let mut out = Vec::with_capacity(lines.len());
    for (k, &(i, l)) in lines.iter().enumerate() {
        match serde_json::from_str(l) {
            Ok(r) => out.push(r),
            Err(_) if torn_tail && k + 1 == lines.len() => {
                tracing::warn!(
                    file = %path.display(),
                    line = i + 1,
                    "dropping a torn last line (the run stopped mid-write)"
                );
            }
            Err(source) => {
                return Err(Error::JsonLine {
                    path: path.to_path_buf(),
                    line: i + 1,
                    source,
                })
            }
        }
    }
    Ok(out)
}

fn read_metrics(path: &Path) -> Result<Vec<Record>> {
    read_metrics_with(path, false)
}

/// Drops metric lines logged after the checkpoint a resumed run restarts from.
fn truncate_metrics(path: &Path, step: u64) -> Result<()> {
    let kept: Vec<String> = read_metrics_with(path, true)?
        .into_iter()
        .filter(|r| r.step() <= step)
        .map(|r| serde_json::to_string(&r).expect("records serialise"))
        .collect();
    let mut text = kept.join("\n");
    if !text.is_empty() {
        text.push('\n');
    }
    write_atomic(path, text.as_bytes())
}

/// Writes one checkpoint folder atomically: everything into a temporary sibling, fsync, then
/// one rename (an existing folder of that name is replaced). With geometry disabled it is a
/// plain base-policy checkpoint (no adapters, router, `strata_config.json` or `vggt`): what the
/// run trained, served as the base policy.
fn save_checkpoint<L: Learner>(
    dir: &Path,
    learner: &L,
    opt: Option<&AdamW>,
    st: &TrainerState,
    geometry: bool,
) -> Result<()> {
    let parent = dir.parent().unwrap_or(Path::new("."));
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = parent.join(format!(".{name}.tmp"));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
    }
    std::fs::create_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
    learner.write_checkpoint(&tmp, geometry)?;
    if let Some(opt) = opt {
        save_safetensors(&tmp.join("optimizer.safetensors"), &opt.state_tensors()?)?;
    }
    write_json_atomic(&tmp.join("trainer_state.json"), st)?;
    sync_dir(&tmp)?;
    let old = parent.join(format!(".{name}.old"));
    if dir.exists() {
        if old.exists() {
            std::fs::remove_dir_all(&old).map_err(|e| Error::io(&old, e))?;
        }
        std::fs::rename(dir, &old).map_err(|e| Error::io(dir, e))?;
    }
    std::fs::rename(&tmp, dir).map_err(|e| Error::io(dir, e))?;
    sync_dir(parent)?;
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(|e| Error::io(&old, e))?;
    }
    Ok(())
}

/// Keeps the newest `keep` step folders.
fn prune_checkpoints(out: &Path, keep: usize) -> Result<()> {
    let dir = out.join("checkpoints");
    let mut steps: Vec<PathBuf> = std::fs::read_dir(&dir)
        .map_err(|e| Error::io(&dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("step_"))
        })
        .collect();
    steps.sort();
    let n = steps.len();
    for p in steps.into_iter().take(n.saturating_sub(keep)) {
        std::fs::remove_dir_all(&p).map_err(|e| Error::io(&p, e))?;
    }
    Ok(())
}

/// Train and dev action loss against updates, as an SVG line chart.
pub fn plot_losses(metrics: &Path, svg: &Path) -> Result<()> {
    let records = read_metrics(metrics)?;
    let train: Vec<(f64, f64)> = records
        .iter()
        .filter_map(|r| match r {
            Record::Train { step, action, .. } => Some((*step as f64, action.value())),
            _ => None,
        })
        .collect();
    let objective = records
        .iter()
        .find_map(|r| match r {
            Record::Train { action, .. } => Some(action.objective()),
            _ => None,
        })
        .unwrap_or(Objective::Flow);
    let dev: Vec<(f64, f64)> = records
        .iter()
        .filter_map(|r| match r {
            Record::Dev { step, dev_loss, .. } => Some((*step as f64, *dev_loss)),
            _ => None,
        })
        .collect();
    let text = crate::plot::line_chart(
        "StrataVLA training",
        "update",
        objective.label(),
        &[("train", "#1f77b4", &train), ("dev", "#d62728", &dev)],
    );
    write_atomic(svg, text.as_bytes())
}
