//! End-to-end training on a LeRobot v3.0 dataset written in the real layout (parquet frames with
//! PNG images, meta/*.parquet, info.json, stats.json): loss falls, Stage I leaves the base policy
//! bit-identical, a stopped run resumes to the uninterrupted run's losses bit for bit, and the
//! checkpoints carry what serving needs.

mod support;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::DType;
use strata_data::sampler::{SamplerConfig, UniformConfig};
use strata_train::config::{Precision, TrainConfig};
use strata_train::data::{DataConfig, TrainData};
use strata_train::labels::WeakLabeler;
use strata_train::params::{Group, ParamStore};
use strata_train::synthetic::{write_dataset, OracleGeometry, SyntheticSpec, INSTRUCTION};
use strata_train::trainer::{train, CheckpointFiles, Record, RunOptions};
use support::bits;

const GEO_DIM: usize = 16;

fn store(seed: u64) -> ParamStore {
    support::store(
        support::pi0_cfg(4),
        support::strata_cfg(GEO_DIM),
        0.05,
        true,
        seed,
    )
}

struct Fixture {
    dir: tempfile::TempDir,
    oracle: OracleGeometry,
}

impl Fixture {
    fn new() -> Self {
        let dir = tempfile::tempdir().unwrap();
        let spec = SyntheticSpec {
            episodes: 10,
            length: 8,
            size: 32,
            seed: 3,
        };
        let oracle = write_dataset(&dir.path().join("data"), &spec, GEO_DIM).unwrap();
        let words = format!("{INSTRUCTION} pick");
        std::fs::write(
            dir.path().join("tokenizer.json"),
            strata_vla::random::word_level_tokenizer_json(&words, 300).unwrap(),
        )
        .unwrap();
        Self { dir, oracle }
    }

    fn data(&self, cfg: &TrainConfig, store: &ParamStore) -> TrainData<'_> {
        TrainData::new(
            &self.dir.path().join("data"),
            &cfg.data,
            store.pi0_config(),
            store.strata_config(),
            &self.dir.path().join("tokenizer.json"),
            &self.oracle,
            WeakLabeler::new(None),
        )
        .unwrap()
    }

    fn files(&self, store: &ParamStore) -> CheckpointFiles {
        CheckpointFiles {
            config_json: serde_json::to_string(store.pi0_config()).unwrap(),
            tokenizer: self.dir.path().join("tokenizer.json"),
            vggt: None,
        }
    }

    fn try_run(
        &self,
        cfg: &TrainConfig,
        out: PathBuf,
        resume: bool,
        stop_after: Option<u64>,
        s: &ParamStore,
    ) -> strata_train::Result<()> {
        let data = self.data(cfg, s);
        let opts = RunOptions {
            out,
            resume,
            progress: false,
            stop_after,
            keep_last: 2,
        };
        train(cfg, s, &data, &self.files(s), &opts).map(drop)
    }

    fn run(
        &self,
        cfg: &TrainConfig,
        name: &str,
        resume: bool,
        stop_after: Option<u64>,
        s: &ParamStore,
    ) {
        self.try_run(cfg, self.dir.path().join(name), resume, stop_after, s)
            .unwrap();
    }

    /// The error of a run expected to fail.
    fn run_err(&self, cfg: &TrainConfig, out: PathBuf, resume: bool, s: &ParamStore) -> String {
        self.try_run(cfg, out, resume, None, s)
            .expect_err("the run should fail")
            .to_string()
    }
}

fn config() -> TrainConfig {
    let mut c = TrainConfig::preset("tiny").unwrap();
    c.data = DataConfig {
        sampler: SamplerConfig::Uniform(UniformConfig {
            dev_fraction: 0.2,
            split_seed: 1,
        }),
        dev_stride: 2,
        ..DataConfig::default()
    };
    c.save_every = 1;
    c
}

/// 150 Stage II updates at batch 4: long enough for the loss to fall.
fn learning_config() -> TrainConfig {
    let mut cfg = config();
    cfg.stage1.steps = 0;
    cfg.stage2.steps = 150;
    cfg.stage2.warmup = 5;
    cfg.batch_size = 4;
    cfg.best_window = 150;
    cfg.eval_every = 150;
    cfg.save_every = 150;
    cfg.n_force = 0;
    cfg
}

fn train_records(run: &Path) -> Vec<Record> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn losses(records: &[Record]) -> Vec<(u64, u64)> {
    records
        .iter()
        .filter_map(|r| match r {
            Record::Train { step, loss, .. } => Some((*step, loss.to_bits())),
            _ => None,
        })
        .collect()
}

#[test]
fn resume_after_a_stop_reproduces_the_uninterrupted_losses_bit_for_bit() {
    let fx = Fixture::new();
    let cfg = config();
    fx.run(&cfg, "full", false, None, &store(1));
    let full = losses(&train_records(&fx.dir.path().join("full")));
    assert_eq!(full.len() as u64, cfg.total_steps());
    // Stop inside Stage I (optimizer moments saved mid-stage) and inside Stage II.
    for stop in [3u64, 8] {
        let name = format!("stopped_{stop}");
        fx.run(&cfg, &name, false, Some(stop), &store(1));
        assert_eq!(
            losses(&train_records(&fx.dir.path().join(&name))).len() as u64,
            stop
        );
        // A fresh process: new parameter store, weights come from the checkpoint.
        fx.run(&cfg, &name, true, None, &store(999));
        let resumed = losses(&train_records(&fx.dir.path().join(&name)));
        assert_eq!(resumed, full, "stop at {stop}: resumed losses differ");
        let a =
            strata_train::io::load_safetensors(&fx.dir.path().join("full/best/model.safetensors"))
                .unwrap();
        let b = strata_train::io::load_safetensors(
            &fx.dir.path().join(format!("{name}/best/model.safetensors")),
        )
        .unwrap();
        assert_eq!(a.len(), b.len());
        for (k, t) in &a {
            assert_eq!(bits(t), bits(&b[k]), "best checkpoint tensor {k} differs");
        }
    }
    // Resuming a finished run, or starting over an existing one, are clear errors / no-ops.
    let err = fx.run_err(&cfg, fx.dir.path().join("full"), false, &store(1));
    assert!(err.contains("already holds a run"), "{err}");
}

/// What a kill or power cut can leave (issue 13): a first `latest.json` never renamed into place
/// (its temp file behind), a checkpoint renamed aside mid-replacement, and a torn last line in
/// metrics.jsonl. `--resume` recovers from each, to the uninterrupted run's losses.
#[test]
fn resume_recovers_from_a_crash_during_a_save_and_a_torn_metrics_line() {
    let fx = Fixture::new();
    let cfg = config();
    fx.run(&cfg, "full", false, None, &store(1));
    let full = losses(&train_records(&fx.dir.path().join("full")));

    // Killed during the very first latest.json write: the step_1 folder is complete.
    let run = fx.dir.path().join("first_save");
    fx.run(&cfg, "first_save", false, Some(1), &store(1));
    std::fs::remove_file(run.join("latest.json")).unwrap();
    let tmp = run.join(".latest.json.tmp-4242");
    std::fs::write(&tmp, b"{\"step\": 1, \"pa").unwrap();
    // Starting over would lose the checkpoint: refused.
    let err = fx.run_err(&cfg, run.clone(), false, &store(1));
    assert!(err.contains("already holds a run"), "{err}");
    fx.run(&cfg, "first_save", true, None, &store(999));
    assert_eq!(
        losses(&train_records(&run)),
        full,
        "after a first-save crash"
    );
    assert!(!tmp.exists(), "the temp file stays behind");

    // Power cut mid-append (a torn line), and mid-replacement of a checkpoint folder.
    let run = fx.dir.path().join("torn");
    fx.run(&cfg, "torn", false, Some(3), &store(1));
    let mut f = std::fs::OpenOptions::new()
        .append(true)
        .open(run.join("metrics.jsonl"))
        .unwrap();
    std::io::Write::write_all(&mut f, b"{\"kind\":\"train\",\"st").unwrap();
    drop(f);
    let step3 = run.join("checkpoints/step_000003");
    std::fs::rename(&step3, run.join("checkpoints/.step_000003.old")).unwrap();
    fx.run(&cfg, "torn", true, None, &store(999));
    assert_eq!(
        losses(&train_records(&run)),
        full,
        "after a torn metrics line"
    );

    // A torn line anywhere but last is real damage: named.
    let run = fx.dir.path().join("damaged");
    fx.run(&cfg, "damaged", false, Some(3), &store(1));
    let text = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    std::fs::write(run.join("metrics.jsonl"), format!("{{oops\n{text}")).unwrap();
    let err = fx.run_err(&cfg, run, true, &store(999));
    assert!(err.contains("metrics.jsonl line 1"), "{err}");
}

/// The paper's order (Appendix "Router Warm-up and Weak Supervision"): Stage I, then g_k on the
/// dev split with the Stage I weights, then Stage II labelled by prior + g_k. The run records
/// the table (RUN/gains.json, a `gains` line in metrics.jsonl); a user table overrides it.
#[test]
fn stage_two_labels_come_from_gains_measured_after_stage_one() {
    let fx = Fixture::new();
    let cfg = config();
    let s = store(4);
    let data = fx.data(&cfg, &s);
    assert!(data.episodes().labeler().gains().is_none());
    let out = fx.dir.path().join("gk");
    let opts = RunOptions {
        out: out.clone(),
        keep_last: 100,
        ..RunOptions::default()
    };
    train(&cfg, &s, &data, &fx.files(&s), &opts).unwrap();
    let table = strata_train::labels::GainTable::load(&out.join("gains.json")).unwrap();
    assert_eq!(table.tasks.len(), 1, "{table:?}");
    // Measured with the weights Stage I ended with, on the dev split.
    let after_one = store(999);
    after_one
        .assign(
            &strata_train::io::load_safetensors(&out.join(format!(
                "checkpoints/step_{:06}/model.safetensors",
                cfg.stage1.steps
            )))
            .unwrap(),
        )
        .unwrap();
    let again =
        strata_train::gain::compute_gains(&after_one, &data, cfg.batch_size, cfg.seed).unwrap();
    assert_eq!(again, table, "gains.json is not the Stage I model's g_k");
    // Stage II's batches are labelled from it.
    assert_eq!(data.episodes().labeler().gains(), Some(&table));
    let gains_lines: Vec<Record> = train_records(&out)
        .into_iter()
        .filter(|r| matches!(r, Record::Gains { .. }))
        .collect();
    assert!(
        matches!(
            gains_lines.as_slice(),
            [Record::Gains { step, source: strata_train::trainer::GainsSource::StageOne, tasks: 1 }]
                if *step == cfg.stage1.steps
        ),
        "{gains_lines:?}"
    );

    // A user table wins, and is what the run records.
    let mut user = table.clone();
    for t in user.tasks.values_mut() {
        t.gain = 0.5;
    }
    let data = fx.data(&cfg, &s);
    data.episodes().set_gains(user.clone());
    let out = fx.dir.path().join("user_gk");
    let opts = RunOptions {
        out: out.clone(),
        ..RunOptions::default()
    };
    train(&cfg, &store(4), &data, &fx.files(&s), &opts).unwrap();
    assert_eq!(
        strata_train::labels::GainTable::load(&out.join("gains.json")).unwrap(),
        user
    );
}

/// The baseline (geometry disabled) writes plain π0 checkpoints — no adapter, router,
/// strata_config.json or vggt — and resumes from them exactly.
#[test]
fn geometry_disabled_runs_write_plain_pi0_checkpoints_and_resume() {
    let fx = Fixture::new();
    let mut cfg = config();
    cfg.geometry = false;
    cfg.stage1.steps = 0;
    fx.run(&cfg, "base_full", false, None, &store(1));
    let records = train_records(&fx.dir.path().join("base_full"));
    // The metric lines say nothing of the untrained router and adapters.
    let mut lines = 0;
    for r in &records {
        if let Record::Train {
            gate,
            labelled,
            router_alpha_mean,
            lr,
            ..
        } = r
        {
            lines += 1;
            assert_eq!((*gate, *labelled, *router_alpha_mean), (None, 0, None));
            assert_eq!(
                lr.keys().map(String::as_str).collect::<Vec<_>>(),
                ["action_expert", "backbone"]
            );
        }
    }
    assert!(lines > 0);
    let full = losses(&records);
    fx.run(&cfg, "base_stop", false, Some(4), &store(1));
    fx.run(&cfg, "base_stop", true, None, &store(999));
    assert_eq!(
        losses(&train_records(&fx.dir.path().join("base_stop"))),
        full
    );
    let ckpt = fx.dir.path().join("base_full/best");
    assert!(!ckpt.join(strata_vla::config::STRATA_CONFIG_FILE).exists());
    assert!(!ckpt.join("vggt").exists());
    let names = strata_train::io::load_safetensors(&ckpt.join("model.safetensors")).unwrap();
    assert!(
        names
            .keys()
            .all(|k| !matches!(Group::of(k), Group::Adapter | Group::Router)),
        "{:?}",
        names
            .keys()
            .filter(|k| k.contains("geometry"))
            .collect::<Vec<_>>()
    );
}

#[test]
fn stage_one_keeps_the_base_policy_and_checkpoints_hold_what_serving_needs() {
    let fx = Fixture::new();
    let mut cfg = config();
    cfg.stage2.steps = 0;
    cfg.n_force = 2;
    let s = store(2);
    let before: HashMap<String, Vec<u32>> = s
        .tensors()
        .iter()
        .map(|(k, t)| (k.clone(), bits(t)))
        .collect();
    fx.run(&cfg, "stage1", false, None, &s);
    let ckpt = fx.dir.path().join("stage1/checkpoints/step_000006");
    let after = strata_train::io::load_safetensors(&ckpt.join("model.safetensors")).unwrap();
    let mut changed = 0;
    for (k, b) in &before {
        let same = &bits(&after[k]) == b;
        match Group::of(k) {
            Group::Backbone | Group::ActionExpert => assert!(same, "Stage I changed {k}"),
            _ => changed += !same as usize,
        }
    }
    assert!(changed > 0);
    for f in [
        "config.json",
        "strata_config.json",
        "norm_stats.json",
        "tokenizer.json",
        "trainer_state.json",
        "strata_processing.json",
    ] {
        assert!(ckpt.join(f).is_file(), "{f} missing");
    }
    // What serving needs to undo the pipeline: absolute actions, the prompt limit trained with.
    let record = strata_models::processing::ProcessingRecord::read(&ckpt)
        .unwrap()
        .unwrap();
    assert_eq!((record.delta_action_dims, record.max_token_len), (0, 48));
    // Normalization stats load as the server reads them.
    strata_models::processing::NormStatsFile::from_openpi_json(ckpt.join("norm_stats.json"))
        .unwrap();
    // The log has forced then router-gated updates.
    let modes: Vec<String> = train_records(&fx.dir.path().join("stage1"))
        .into_iter()
        .filter_map(|r| match r {
            Record::Train { gate_mode, .. } => Some(gate_mode),
            _ => None,
        })
        .collect();
    assert_eq!(
        modes,
        ["forced", "forced", "router", "router", "router", "router"]
    );
    assert!(fx.dir.path().join("stage1/loss.svg").is_file());
}

#[test]
fn loss_falls_on_the_synthetic_task() {
    let fx = Fixture::new();
    let mut cfg = learning_config();
    cfg.eval_every = 50;
    let s = store(4);
    let data = fx.data(&cfg, &s);
    let summary = train(
        &cfg,
        &s,
        &data,
        &fx.files(&s),
        &RunOptions {
            out: fx.dir.path().join("run"),
            keep_last: 1,
            ..RunOptions::default()
        },
    )
    .unwrap();
    let avg = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (first, last) = (avg(&summary.first_losses), avg(&summary.last_losses));
    println!(
        "flow loss: first 10 updates {first:.4}, last 10 {last:.4}; dev {:?}",
        summary.dev_losses
    );
    assert!(last < 0.8 * first, "loss did not fall: {first} → {last}");
    let dev: Vec<f64> = summary.dev_losses.iter().map(|d| d.1).collect();
    assert!(
        dev.last().unwrap() < dev.first().unwrap(),
        "dev loss {dev:?}"
    );
}

/// The trainer with gradient checkpointing reproduces the plain run's losses through both
/// stages (same gradients up to float summation order, so the runs agree to float noise).
#[test]
fn gradient_checkpointing_reproduces_the_plain_run() {
    let fx = Fixture::new();
    let mut cfg = config();
    cfg.save_every = 6;
    let mut runs = Vec::new();
    for on in [false, true] {
        cfg.gradient_checkpointing = on;
        let s = store(4);
        fx.run(&cfg, &format!("ckpt_{on}"), false, None, &s);
        let recs = train_records(&fx.dir.path().join(format!("ckpt_{on}")));
        runs.push(
            recs.iter()
                .filter_map(|r| match r {
                    Record::Train { loss, .. } => Some(*loss),
                    _ => None,
                })
                .collect::<Vec<f64>>(),
        );
    }
    assert_eq!(runs[0].len(), 12);
    for (step, (a, b)) in runs[0].iter().zip(&runs[1]).enumerate() {
        assert!(
            (a - b).abs() <= 1e-4 * a.abs(),
            "update {step}: plain {a} vs checkpointed {b}"
        );
    }
}

/// The paper's precision (policy and adapters in bf16, LayerNorms, heads and the loss in f32)
/// over f32 master weights, with checkpointing, learns the synthetic task as f32 does; the
/// weights and the optimizer stay f32. bf16 runs on the CPU here by widening each product to
/// f32 (candle), which rounds like bf16 compute with f32 accumulation.
#[test]
fn bf16_autocast_learns_the_synthetic_task() {
    let fx = Fixture::new();
    let mut cfg = learning_config();
    let mut flow = Vec::new();
    for precision in [Precision::F32, Precision::paper()] {
        cfg.precision = precision;
        cfg.gradient_checkpointing = !precision.is_f32();
        let s = store(4);
        let data = fx.data(&cfg, &s);
        let out = fx.dir.path().join(format!("{:?}", precision.policy));
        let opts = RunOptions {
            out,
            keep_last: 1,
            ..RunOptions::default()
        };
        let summary = train(&cfg, &s, &data, &fx.files(&s), &opts).unwrap();
        assert!(s.vars().values().all(|v| v.dtype() == DType::F32));
        let avg = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        flow.push((avg(&summary.first_losses), avg(&summary.last_losses)));
    }
    println!(
        "flow loss (first 10, last 10): f32 {:?}, bf16 {:?}",
        flow[0], flow[1]
    );
    let ((f32_first, f32_last), (bf_first, bf_last)) = (flow[0], flow[1]);
    assert!(
        bf_last < 0.8 * bf_first,
        "bf16 loss did not fall: {bf_first} → {bf_last}"
    );
    assert!(
        (bf_first - f32_first).abs() < 0.05 * f32_first,
        "bf16 starts at {bf_first}, f32 at {f32_first}"
    );
    assert!(
        bf_last < 1.25 * f32_last,
        "bf16 ends at {bf_last}, f32 at {f32_last}"
    );
}

/// A finished run resumed with more Stage II updates continues from its last step; resumed with
/// the same length it stays finished.
#[test]
fn a_finished_run_resumed_with_more_updates_continues() {
    let fx = Fixture::new();
    let mut cfg = config();
    cfg.save_every = 3;
    let s = store(4);
    fx.run(&cfg, "longer", false, None, &s);
    let run = fx.dir.path().join("longer");
    assert_eq!(losses(&train_records(&run)).len(), 12);
    fx.run(&cfg, "longer", true, None, &s);
    assert_eq!(
        losses(&train_records(&run)).len(),
        12,
        "same length: nothing to do"
    );
    cfg.stage2.steps += 3;
    fx.run(&cfg, "longer", true, None, &s);
    let steps: Vec<u64> = losses(&train_records(&run)).iter().map(|l| l.0).collect();
    assert_eq!(steps, (1..=15).collect::<Vec<_>>());
}
