//! Samplers of the paper's Appendix ("Data sampling"): empirical frequencies against the
//! specified weights (within 5 binomial standard errors), splits, determinism and errors.

use std::collections::{BTreeMap, BTreeSet};

use strata_base::rng::SplitMix64;
use strata_data::sampler::{
    CategorySceneConfig, EpisodeDesc, Sampler, SamplerConfig, Split, SuiteMixtureConfig,
    SuiteWeight, TemperatureConfig, UniformConfig, LIBERO_SUITE_WEIGHTS,
};
use strata_data::Error;

const DRAWS: usize = 200_000;

/// `count / n` is within 5 binomial standard errors `sqrt(p(1-p)/n)` of `p`.
fn assert_freq(what: &str, count: usize, n: usize, p: f64) {
    let f = count as f64 / n as f64;
    let se = (p * (1.0 - p) / n as f64).sqrt();
    assert!(
        (f - p).abs() <= 5.0 * se + 1e-12,
        "{what}: frequency {f:.5} vs p = {p:.5} (5 se = {:.5})",
        5.0 * se
    );
}

fn draws(sampler: &Sampler, seed: u64, n: usize) -> Vec<(usize, usize)> {
    let mut rng = SplitMix64::new(seed);
    (0..n).map(|_| sampler.sample(&mut rng)).collect()
}

fn by_index(episodes: &[EpisodeDesc]) -> BTreeMap<usize, &EpisodeDesc> {
    episodes.iter().map(|e| (e.index, e)).collect()
}

fn input_message(err: Error) -> String {
    match err {
        Error::Input(m) => m,
        other => panic!("expected an input error, got {other}"),
    }
}

/// LIBERO-like: suites with 3, 2, 4 and 1 tasks; task k of a suite has 2 + k demos of varying
/// lengths (so episode-uniform sampling would not give the suite weights).
fn libero_episodes() -> Vec<EpisodeDesc> {
    let mut out = Vec::new();
    let tasks = [3usize, 2, 4, 1];
    for (s, &(suite, _)) in LIBERO_SUITE_WEIGHTS.iter().enumerate() {
        for k in 0..tasks[s] {
            for _ in 0..2 + k {
                let index = out.len();
                let length = 5 + (index * 7) % 23;
                out.push(
                    EpisodeDesc::new(index, length, format!("{suite} task {k}")).with_suite(suite),
                );
            }
        }
    }
    out
}

#[test]
fn suite_mixture_matches_suite_task_and_demo_weights() {
    let episodes = libero_episodes();
    let meta = by_index(&episodes);
    let config: SamplerConfig = serde_json::from_str(r#"{"kind": "suite_mixture"}"#).unwrap();
    let sampler = config.build(&episodes).unwrap();
    assert_eq!(sampler.kind(), "suite_mixture");
    assert_eq!(sampler.train_episodes().len(), episodes.len());
    assert!(sampler.dev_episodes().is_empty());

    let samples = draws(&sampler, 7, DRAWS);
    let mut per_suite: BTreeMap<&str, usize> = BTreeMap::new();
    let mut per_task: BTreeMap<&str, usize> = BTreeMap::new();
    let mut per_episode: BTreeMap<usize, usize> = BTreeMap::new();
    for &(i, t) in &samples {
        let e = meta[&i];
        assert!(
            t < e.length,
            "t = {t} out of range for episode {i} (length {})",
            e.length
        );
        *per_suite.entry(e.suite.as_deref().unwrap()).or_default() += 1;
        *per_task.entry(e.task.as_str()).or_default() += 1;
        *per_episode.entry(i).or_default() += 1;
    }
    for (suite, weight) in LIBERO_SUITE_WEIGHTS {
        assert_freq(suite, per_suite[suite], DRAWS, weight);
        let tasks: BTreeSet<&str> = episodes
            .iter()
            .filter(|e| e.suite.as_deref() == Some(suite))
            .map(|e| e.task.as_str())
            .collect();
        for task in &tasks {
            let p_task = weight / tasks.len() as f64;
            assert_freq(task, per_task[task], DRAWS, p_task);
            let demos: Vec<&EpisodeDesc> = episodes.iter().filter(|e| &e.task == task).collect();
            for e in &demos {
                let p = p_task / demos.len() as f64;
                let c = per_episode.get(&e.index).copied().unwrap_or(0);
                assert_freq(&format!("episode {}", e.index), c, DRAWS, p);
            }
        }
    }
}

#[test]
fn suite_mixture_custom_weights_and_zero_weight() {
    let episodes = libero_episodes();
    let meta = by_index(&episodes);
    let config = SuiteMixtureConfig {
        suites: vec![
            SuiteWeight {
                name: "libero_spatial".into(),
                weight: 3.0,
            },
            SuiteWeight {
                name: "libero_object".into(),
                weight: 1.0,
            },
            SuiteWeight {
                name: "libero_goal".into(),
                weight: 0.0,
            },
            SuiteWeight {
                name: "libero_10".into(),
                weight: 0.0,
            },
        ],
        ..Default::default()
    };
    let sampler = Sampler::suite_mixture(&config, &episodes).unwrap();
    let goal_or_10 =
        |e: &EpisodeDesc| matches!(e.suite.as_deref(), Some("libero_goal" | "libero_10"));
    // Zero-weight suites are neither train nor dev.
    for e in episodes.iter().filter(|e| goal_or_10(e)) {
        assert!(!sampler.train_episodes().contains(&e.index));
    }
    let samples = draws(&sampler, 1, DRAWS);
    let spatial = samples
        .iter()
        .filter(|(i, _)| meta[i].suite.as_deref() == Some("libero_spatial"))
        .count();
    assert!(samples.iter().all(|(i, _)| !goal_or_10(meta[i])));
    assert_freq("libero_spatial", spatial, DRAWS, 0.75);
}

#[test]
fn suite_mixture_errors_name_the_suite_or_episode() {
    let episodes: Vec<EpisodeDesc> = libero_episodes()
        .into_iter()
        .filter(|e| e.suite.as_deref() != Some("libero_goal"))
        .collect();
    let err = Sampler::suite_mixture(&SuiteMixtureConfig::default(), &episodes).unwrap_err();
    let m = input_message(err);
    assert!(
        m.contains("libero_goal") && !m.contains("libero_object"),
        "{m}"
    );

    let mut episodes = libero_episodes();
    episodes[3].suite = None;
    let m = input_message(Sampler::suite_mixture(&Default::default(), &episodes).unwrap_err());
    assert!(m.contains("episode 3"), "{m}");

    let mut episodes = libero_episodes();
    episodes[5].suite = Some("libero_90".into());
    let m = input_message(Sampler::suite_mixture(&Default::default(), &episodes).unwrap_err());
    assert!(m.contains("libero_90") && m.contains("episode 5"), "{m}");

    let m = input_message(Sampler::suite_mixture(&Default::default(), &[]).unwrap_err());
    assert!(m.contains("no episodes"), "{m}");
}

/// Groups of 1, 4, 9, 16, 25 and 100 episodes.
fn grouped_episodes(sizes: &[usize]) -> Vec<EpisodeDesc> {
    let mut out = Vec::new();
    for (g, &n) in sizes.iter().enumerate() {
        for _ in 0..n {
            let index = out.len();
            out.push(EpisodeDesc::new(
                index,
                3 + index % 11,
                format!("instruction {g}"),
            ));
        }
    }
    out
}

#[test]
fn temperature_gives_sqrt_group_sizes() {
    let sizes = [1usize, 4, 9, 16, 25, 100];
    let episodes = grouped_episodes(&sizes);
    let meta = by_index(&episodes);
    let config = TemperatureConfig {
        dev_fraction: 0.0,
        ..Default::default()
    };
    let sampler = Sampler::instruction_temperature(&config, &episodes).unwrap();
    let samples = draws(&sampler, 3, DRAWS);
    let mut per_group: BTreeMap<&str, usize> = BTreeMap::new();
    let mut per_episode: BTreeMap<usize, usize> = BTreeMap::new();
    for &(i, t) in &samples {
        assert!(t < meta[&i].length);
        *per_group.entry(meta[&i].task.as_str()).or_default() += 1;
        *per_episode.entry(i).or_default() += 1;
    }
    // sqrt: 1, 2, 3, 4, 5, 10 out of 25.
    let z: f64 = sizes.iter().map(|&n| (n as f64).sqrt()).sum();
    assert_eq!(z, 25.0);
    for (g, &n) in sizes.iter().enumerate() {
        let p = (n as f64).sqrt() / z;
        let name = format!("instruction {g}");
        assert_freq(&name, per_group[name.as_str()], DRAWS, p);
        for e in episodes.iter().filter(|e| e.task == name) {
            let c = per_episode.get(&e.index).copied().unwrap_or(0);
            assert_freq(&format!("episode {}", e.index), c, DRAWS, p / n as f64);
        }
    }

    // T = 1 is proportional to group size; T = 0 uniform over groups.
    for (t, expect) in [(1.0, 100.0 / 155.0), (0.0, 1.0 / 6.0)] {
        let config = TemperatureConfig {
            temperature: t,
            dev_fraction: 0.0,
            ..Default::default()
        };
        let sampler = Sampler::instruction_temperature(&config, &episodes).unwrap();
        let big = draws(&sampler, 4, DRAWS)
            .iter()
            .filter(|(i, _)| meta[i].task == "instruction 5")
            .count();
        assert_freq(&format!("T = {t}"), big, DRAWS, expect);
    }
}

#[test]
fn temperature_counts_training_episodes_after_the_dev_split() {
    let sizes = [2usize, 7, 30, 61, 150, 250];
    let episodes = grouped_episodes(&sizes);
    let meta = by_index(&episodes);
    let sampler = SamplerConfig::InstructionTemperature(Default::default())
        .build(&episodes)
        .unwrap();
    let train: BTreeSet<usize> = sampler.train_episodes().iter().copied().collect();
    let mut n_train: BTreeMap<&str, usize> = BTreeMap::new();
    for &i in &train {
        *n_train.entry(meta[&i].task.as_str()).or_default() += 1;
    }
    assert_eq!(sampler.dev_episodes().len(), 10); // round(0.02 · 500)
    let z: f64 = n_train.values().map(|&n| (n as f64).sqrt()).sum();
    let samples = draws(&sampler, 11, DRAWS);
    assert!(samples.iter().all(|(i, _)| train.contains(i)));
    for (task, &n) in &n_train {
        let c = samples
            .iter()
            .filter(|(i, _)| meta[i].task == *task)
            .count();
        assert_freq(task, c, DRAWS, (n as f64).sqrt() / z);
    }
}

fn assert_partition(sampler: &Sampler, episodes: &[EpisodeDesc]) {
    let train: BTreeSet<usize> = sampler.train_episodes().iter().copied().collect();
    let dev: BTreeSet<usize> = sampler.dev_episodes().iter().copied().collect();
    assert!(train.is_disjoint(&dev), "train and dev share episodes");
    let all: BTreeSet<usize> = episodes.iter().map(|e| e.index).collect();
    assert_eq!(train.union(&dev).copied().collect::<BTreeSet<_>>(), all);
}

#[test]
fn temperature_dev_split_is_disjoint_stratified_and_seeded() {
    let sizes = [2usize, 7, 30, 61, 150, 250];
    let episodes = grouped_episodes(&sizes);
    let meta = by_index(&episodes);
    let split = |seed: u64, eps: &[EpisodeDesc]| {
        let config = TemperatureConfig {
            split_seed: seed,
            ..Default::default()
        };
        Sampler::instruction_temperature(&config, eps).unwrap()
    };
    let a = split(5, &episodes);
    assert_partition(&a, &episodes);
    // Every group keeps training episodes.
    for g in 0..sizes.len() {
        let task = format!("instruction {g}");
        assert!(
            a.train_episodes().iter().any(|i| meta[i].task == task),
            "{task}"
        );
    }
    // Largest remainder of 10 · n / 500 = 0.04, 0.14, 0.6, 1.22, 3, 5: floors give 9, the
    // largest remainder (0.6, the 30-group) the tenth.
    let dev_per_group = |s: &Sampler| {
        let mut m: BTreeMap<String, usize> = BTreeMap::new();
        for i in s.dev_episodes() {
            *m.entry(meta[i].task.clone()).or_default() += 1;
        }
        m
    };
    let expected: BTreeMap<String, usize> = [(2, 1), (3, 1), (4, 3), (5, 5)]
        .into_iter()
        .map(|(g, n)| (format!("instruction {g}"), n))
        .collect();
    assert_eq!(dev_per_group(&a), expected);

    // Deterministic per seed and independent of the input order; another seed differs.
    assert_eq!(split(5, &episodes).dev_episodes(), a.dev_episodes());
    let mut reversed = episodes.clone();
    reversed.reverse();
    assert_eq!(split(5, &reversed).dev_episodes(), a.dev_episodes());
    assert_ne!(split(6, &episodes).dev_episodes(), a.dev_episodes());

    // At least one dev episode from 2 episodes; none from 1.
    let two = grouped_episodes(&[2]);
    let s = split(0, &two);
    assert_eq!((s.train_episodes().len(), s.dev_episodes().len()), (1, 1));
    let one = grouped_episodes(&[1]);
    assert_eq!(split(0, &one).dev_episodes().len(), 0);

    // Only single-episode groups: one whole group goes to dev and is never drawn.
    let singles = grouped_episodes(&[1; 10]);
    let s = split(0, &singles);
    assert_partition(&s, &singles);
    assert_eq!(s.dev_episodes().len(), 1);
    let dev = s.dev_episodes()[0];
    assert!(draws(&s, 2, 10_000).iter().all(|&(i, _)| i != dev));
}

/// Category A: scenes a1 (40), a2 (40); category B: b1 (40), b2 (10), b3 (1).
fn category_episodes() -> Vec<EpisodeDesc> {
    let pairs = [
        ("A", "a1", 40usize),
        ("A", "a2", 40),
        ("B", "b1", 40),
        ("B", "b2", 10),
        ("B", "b3", 1),
    ];
    let mut out = Vec::new();
    for (c, s, n) in pairs {
        for _ in 0..n {
            let index = 1000 + out.len() * 3; // dataset indices need not be dense
            out.push(
                EpisodeDesc::new(index, 4 + out.len() % 9, format!("task of {s}"))
                    .with_category_scene(c, s),
            );
        }
    }
    out
}

#[test]
fn category_scene_split_is_36_4_per_pair() {
    let episodes = category_episodes();
    let meta = by_index(&episodes);
    let sampler = Sampler::category_scene(&CategorySceneConfig::default(), &episodes).unwrap();
    assert_partition(&sampler, &episodes);
    let count = |list: &[usize]| {
        let mut m: BTreeMap<&str, usize> = BTreeMap::new();
        for i in list {
            *m.entry(meta[i].scene.as_deref().unwrap()).or_default() += 1;
        }
        m
    };
    let train = count(sampler.train_episodes());
    let dev = count(sampler.dev_episodes());
    for s in ["a1", "a2", "b1"] {
        assert_eq!((train[s], dev[s]), (36, 4), "scene {s}");
    }
    assert_eq!((train["b2"], dev["b2"]), (9, 1));
    assert_eq!((train["b3"], dev.get("b3").copied().unwrap_or(0)), (1, 0));

    let config = CategorySceneConfig {
        split_seed: 9,
        ..Default::default()
    };
    let again = Sampler::category_scene(&config, &episodes).unwrap();
    let same = Sampler::category_scene(&config, &episodes).unwrap();
    assert_eq!(again.dev_episodes(), same.dev_episodes());
    assert_ne!(again.dev_episodes(), sampler.dev_episodes());
    assert_eq!(count(again.dev_episodes()), dev);
}

#[test]
fn category_scene_frequencies_uniform_and_weighted() {
    let episodes = category_episodes();
    let meta = by_index(&episodes);
    let sampler = Sampler::category_scene(&CategorySceneConfig::default(), &episodes).unwrap();
    let dev: BTreeSet<usize> = sampler.dev_episodes().iter().copied().collect();
    let samples = draws(&sampler, 21, DRAWS);
    let mut per_scene: BTreeMap<&str, usize> = BTreeMap::new();
    let mut per_episode: BTreeMap<usize, usize> = BTreeMap::new();
    for &(i, t) in &samples {
        assert!(!dev.contains(&i), "dev episode {i} drawn");
        assert!(t < meta[&i].length);
        *per_scene
            .entry(meta[&i].scene.as_deref().unwrap())
            .or_default() += 1;
        *per_episode.entry(i).or_default() += 1;
    }
    let scene_p = [
        ("a1", 0.25),
        ("a2", 0.25),
        ("b1", 0.5 / 3.0),
        ("b2", 0.5 / 3.0),
        ("b3", 0.5 / 3.0),
    ];
    let a: usize = per_scene["a1"] + per_scene["a2"];
    assert_freq("category A", a, DRAWS, 0.5);
    for (s, p) in scene_p {
        assert_freq(s, per_scene[s], DRAWS, p);
        let train: Vec<usize> = sampler
            .train_episodes()
            .iter()
            .copied()
            .filter(|i| meta[i].scene.as_deref() == Some(s))
            .collect();
        for i in &train {
            let c = per_episode.get(i).copied().unwrap_or(0);
            assert_freq(&format!("episode {i}"), c, DRAWS, p / train.len() as f64);
        }
    }

    let config: SamplerConfig = serde_json::from_str(
        r#"{"kind": "category_scene", "category_weights": {"A": 3, "B": 1},
            "scene_weights": {"a1": 1, "a2": 1, "b1": 2, "b2": 1, "b3": 1}}"#,
    )
    .unwrap();
    let sampler = config.build(&episodes).unwrap();
    let samples = draws(&sampler, 22, DRAWS);
    let b1 = samples
        .iter()
        .filter(|(i, _)| meta[i].scene.as_deref() == Some("b1"))
        .count();
    let a = samples
        .iter()
        .filter(|(i, _)| meta[i].category.as_deref() == Some("A"))
        .count();
    assert_freq("weighted A", a, DRAWS, 0.75);
    assert_freq("weighted b1", b1, DRAWS, 0.25 * 0.5);
}

#[test]
fn category_scene_errors_name_the_episode_or_weight() {
    let mut episodes = category_episodes();
    episodes[7].scene = None;
    let name = format!("episode {}", episodes[7].index);
    let m = input_message(Sampler::category_scene(&Default::default(), &episodes).unwrap_err());
    assert!(m.contains(&name) && m.contains("scene"), "{m}");

    let mut episodes = category_episodes();
    episodes[0].category = None;
    let m = input_message(Sampler::category_scene(&Default::default(), &episodes).unwrap_err());
    assert!(m.contains("episode 1000") && m.contains("category"), "{m}");

    let episodes = category_episodes();
    let config = CategorySceneConfig {
        category_weights: Some([("A".to_string(), 1.0)].into()),
        ..Default::default()
    };
    let m = input_message(Sampler::category_scene(&config, &episodes).unwrap_err());
    assert!(m.contains("\"B\""), "{m}");
    let config = CategorySceneConfig {
        category_weights: Some(
            [("A", 1.0), ("B", 1.0), ("C", 1.0)]
                .map(|(k, v)| (k.to_string(), v))
                .into(),
        ),
        ..Default::default()
    };
    let m = input_message(Sampler::category_scene(&config, &episodes).unwrap_err());
    assert!(m.contains("\"C\""), "{m}");
}

#[test]
fn uniform_is_uniform_over_frames() {
    let episodes = vec![
        EpisodeDesc::new(0, 1, "a"),
        EpisodeDesc::new(4, 5, "a"),
        EpisodeDesc::new(9, 10, "b"),
        EpisodeDesc::new(2, 24, "c"),
    ];
    let total = 40.0;
    let sampler = Sampler::uniform(&UniformConfig::default(), &episodes).unwrap();
    assert_eq!(sampler.train_episodes(), &[0, 2, 4, 9]);
    let samples = draws(&sampler, 8, DRAWS);
    for e in &episodes {
        for t in 0..e.length {
            let c = samples.iter().filter(|&&s| s == (e.index, t)).count();
            assert_freq(&format!("({}, {t})", e.index), c, DRAWS, 1.0 / total);
        }
    }
    assert!(samples.iter().all(|&(i, t)| t < episodes
        .iter()
        .find(|e| e.index == i)
        .unwrap()
        .length));
}

#[test]
fn timesteps_are_uniform_within_an_episode() {
    // One 10-frame episode per group: t must be uniform over 0..10 (and never 10).
    let episodes: Vec<EpisodeDesc> = (0..3)
        .map(|i| EpisodeDesc::new(i, 10, format!("g{i}")))
        .collect();
    let config = TemperatureConfig {
        dev_fraction: 0.0,
        ..Default::default()
    };
    let sampler = Sampler::instruction_temperature(&config, &episodes).unwrap();
    let mut bins = [0usize; 10];
    for (_, t) in draws(&sampler, 13, DRAWS) {
        bins[t] += 1; // panics if t >= 10
    }
    for (t, &c) in bins.iter().enumerate() {
        assert_freq(&format!("t = {t}"), c, DRAWS, 0.1);
    }
}

#[test]
fn same_rng_state_gives_the_same_sequence() {
    let configs = [
        (
            SamplerConfig::SuiteMixture(Default::default()),
            libero_episodes(),
        ),
        (
            SamplerConfig::InstructionTemperature(Default::default()),
            grouped_episodes(&[3, 5, 8]),
        ),
        (
            SamplerConfig::CategoryScene(Default::default()),
            category_episodes(),
        ),
        (
            SamplerConfig::Uniform(Default::default()),
            grouped_episodes(&[3, 5, 8]),
        ),
    ];
    for (config, episodes) in configs {
        let sampler = config.build(&episodes).unwrap();
        let mut rng = SplitMix64::new(42);
        let first: Vec<_> = (0..500).map(|_| sampler.sample(&mut rng)).collect();
        let saved = rng.state();
        let rest: Vec<_> = (0..500).map(|_| sampler.sample(&mut rng)).collect();
        let mut resumed = SplitMix64::new(saved);
        let again: Vec<_> = (0..500).map(|_| sampler.sample(&mut resumed)).collect();
        assert_eq!(rest, again, "{config:?}");
        // A rebuilt sampler draws the same sequence from the same seed.
        let rebuilt = config.build(&episodes).unwrap();
        let mut rng = SplitMix64::new(42);
        let replay: Vec<_> = (0..500).map(|_| rebuilt.sample(&mut rng)).collect();
        assert_eq!(first, replay, "{config:?}");
        assert_ne!(first, rest);
    }
}

#[test]
fn dev_anchors_walk_every_dev_episode_on_a_stride() {
    let episodes = category_episodes();
    let sampler = Sampler::category_scene(&Default::default(), &episodes).unwrap();
    let lengths: BTreeMap<usize, usize> = episodes.iter().map(|e| (e.index, e.length)).collect();

    let all: Vec<(usize, usize)> = sampler.dev_anchors(1).unwrap().collect();
    let expected: Vec<(usize, usize)> = sampler
        .dev_episodes()
        .iter()
        .flat_map(|&i| (0..lengths[&i]).map(move |t| (i, t)))
        .collect();
    assert_eq!(all, expected);

    let strided = sampler.dev_anchors(3).unwrap();
    let n = strided.len();
    let strided: Vec<(usize, usize)> = strided.collect();
    assert_eq!(n, strided.len());
    let expected: Vec<(usize, usize)> = sampler
        .dev_episodes()
        .iter()
        .flat_map(|&i| (0..lengths[&i]).step_by(3).map(move |t| (i, t)))
        .collect();
    assert_eq!(strided, expected);

    let train_frames: usize = sampler.train_episodes().iter().map(|i| lengths[i]).sum();
    assert_eq!(
        sampler.anchors(Split::Train, 1).unwrap().len(),
        train_frames
    );
    assert!(sampler.dev_anchors(0).is_err());
}

#[test]
fn config_json_names_the_sampler() {
    let c: SamplerConfig = serde_json::from_str(r#"{"kind": "suite_mixture"}"#).unwrap();
    let SamplerConfig::SuiteMixture(m) = &c else {
        panic!("{c:?}")
    };
    let w: Vec<(&str, f64)> = m
        .suites
        .iter()
        .map(|s| (s.name.as_str(), s.weight))
        .collect();
    assert_eq!(w, LIBERO_SUITE_WEIGHTS.to_vec());

    let c: SamplerConfig =
        serde_json::from_str(r#"{"kind": "instruction_temperature", "temperature": 0.7}"#).unwrap();
    assert_eq!(
        c,
        SamplerConfig::InstructionTemperature(TemperatureConfig {
            temperature: 0.7,
            dev_fraction: 0.02,
            split_seed: 0
        })
    );
    let c: SamplerConfig = serde_json::from_str(r#"{"kind": "category_scene"}"#).unwrap();
    assert_eq!(
        c,
        SamplerConfig::CategoryScene(CategorySceneConfig::default())
    );
    let c: SamplerConfig =
        serde_json::from_str(r#"{"kind": "uniform", "dev_fraction": 0.1}"#).unwrap();
    let back: SamplerConfig = serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
    assert_eq!(c, back);

    assert!(
        serde_json::from_str::<SamplerConfig>(r#"{"kind": "uniform", "temprature": 1}"#).is_err()
    );
    assert!(serde_json::from_str::<SamplerConfig>(r#"{"kind": "nope"}"#).is_err());

    let bad = SamplerConfig::Uniform(UniformConfig {
        dev_fraction: 1.0,
        split_seed: 0,
    });
    let m = input_message(bad.build(&grouped_episodes(&[3])).unwrap_err());
    assert!(m.contains("dev_fraction"), "{m}");
}

#[test]
fn bad_episode_lists_are_errors() {
    let dup = vec![EpisodeDesc::new(3, 5, "a"), EpisodeDesc::new(3, 6, "b")];
    let m = input_message(Sampler::uniform(&Default::default(), &dup).unwrap_err());
    assert!(m.contains("episode index 3"), "{m}");
    let empty = vec![EpisodeDesc::new(0, 5, "a"), EpisodeDesc::new(8, 0, "b")];
    let m = input_message(Sampler::uniform(&Default::default(), &empty).unwrap_err());
    assert!(m.contains("episode 8"), "{m}");
}
