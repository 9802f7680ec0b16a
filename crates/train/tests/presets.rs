//! Every training preset against the paper, cell by cell: Table `tab:optimization_details`
//! (the StrataVLA paper's appendix, lines 588–687 of its LaTeX source), the samplers and dev splits of
//! §"Dataset Construction and Sampling", N_force, λ and the router dropout. The table is copied
//! here by hand from the paper, not from the presets.

use strata_data::sampler::SamplerConfig;
use strata_train::config::{ComputeDtype, FlowTime, TrainConfig};

/// (preset, stage, steps, batch, backbone LR, action LR, GA LR, router LR, warm-up); a dash is
/// a frozen module, 0 here.
type Row = (&'static str, u8, u64, usize, f64, f64, f64, f64, u64);

const TABLE: [Row; 6] = [
    ("libero", 1, 8_000, 128, 0.0, 0.0, 1.0e-4, 3.0e-4, 500),
    (
        "libero", 2, 72_000, 128, 2.0e-5, 5.0e-5, 8.0e-5, 1.0e-4, 1_000,
    ),
    ("simplerenv", 1, 7_000, 128, 0.0, 0.0, 1.0e-4, 3.0e-4, 500),
    (
        "simplerenv",
        2,
        63_000,
        128,
        2.0e-5,
        5.0e-5,
        8.0e-5,
        1.0e-4,
        1_000,
    ),
    ("real_world", 1, 3_000, 64, 0.0, 0.0, 1.0e-4, 2.0e-4, 300),
    (
        "real_world",
        2,
        27_000,
        64,
        1.0e-5,
        3.0e-5,
        5.0e-5,
        1.0e-4,
        500,
    ),
];

#[test]
fn presets_follow_the_optimization_table_cell_by_cell() {
    for (name, stage, steps, batch, backbone, action, ga, router, warmup) in TABLE {
        let c = TrainConfig::preset(name).unwrap();
        let s = if stage == 1 { &c.stage1 } else { &c.stage2 };
        let at = |cell: &str| format!("{name} stage {stage} {cell}");
        assert_eq!(s.steps, steps, "{}", at("steps"));
        assert_eq!(c.batch_size, batch, "{}", at("batch"));
        assert_eq!(s.lr.backbone, backbone, "{}", at("backbone LR"));
        assert_eq!(s.lr.action_expert, action, "{}", at("action LR"));
        assert_eq!(s.lr.adapter, ga, "{}", at("GA LR"));
        assert_eq!(s.lr.router, router, "{}", at("router LR"));
        assert_eq!(s.warmup, warmup, "{}", at("warm-up"));
    }
    // Total budgets (lines 799–801): 80K, 70K, 30K updates.
    for (name, total) in [
        ("libero", 80_000),
        ("simplerenv", 70_000),
        ("real_world", 30_000),
    ] {
        assert_eq!(
            TrainConfig::preset(name).unwrap().total_steps(),
            total,
            "{name}"
        );
    }
}

#[test]
fn presets_follow_the_appendix_text() {
    for name in ["libero", "simplerenv", "real_world"] {
        let c = TrainConfig::preset(name).unwrap();
        // Lines 779–785, 802–805, 852–860, 905, 922; π0's flow-time draw by default.
        assert_eq!(
            (c.adamw.beta1, c.adamw.beta2, c.adamw.eps),
            (0.9, 0.95, 1e-8)
        );
        assert_eq!((c.adamw.weight_decay, c.adamw.max_grad_norm), (0.01, 1.0));
        assert_eq!(c.min_lr_ratio, 0.1);
        assert_eq!(c.best_window, 5_000);
        assert_eq!(c.n_force, if name == "real_world" { 300 } else { 500 });
        assert_eq!(c.gate_loss_weight, 0.05);
        assert_eq!(c.router_dropout, 0.1);
        assert_eq!(c.flow_time, FlowTime::Beta);
        // Line 249: PaliGemma and the expert in BF16, VGGT in FP16, checkpointed joint layers.
        assert!(c.gradient_checkpointing);
        assert_eq!(
            (c.precision.policy, c.precision.geometry_expert),
            (ComputeDtype::Bf16, ComputeDtype::F16)
        );
        assert_eq!(
            c.data.geometry_resize,
            Some(224),
            "what openpi clients send"
        );
        c.validate().unwrap();
    }
    match TrainConfig::preset("libero").unwrap().data.sampler {
        SamplerConfig::SuiteMixture(m) => {
            let w: Vec<(String, f64)> = m.suites.into_iter().map(|s| (s.name, s.weight)).collect();
            assert_eq!(
                w,
                [
                    ("libero_spatial".to_string(), 0.30),
                    ("libero_object".into(), 0.20),
                    ("libero_goal".into(), 0.20),
                    ("libero_10".into(), 0.30)
                ]
            );
            // The paper sizes no LIBERO dev split: SimplerEnv's 2 % (see config.rs).
            assert_eq!(m.dev_fraction, 0.02);
        }
        other => panic!("libero samples {other:?}"),
    }
    match TrainConfig::preset("simplerenv").unwrap().data.sampler {
        SamplerConfig::InstructionTemperature(t) => {
            assert_eq!((t.temperature, t.dev_fraction), (0.5, 0.02))
        }
        other => panic!("simplerenv samples {other:?}"),
    }
    match TrainConfig::preset("real_world").unwrap().data.sampler {
        SamplerConfig::CategoryScene(c) => assert_eq!(c.dev_fraction, 4.0 / 40.0),
        other => panic!("real_world samples {other:?}"),
    }
}
