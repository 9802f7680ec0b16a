//! Delta-action training (openpi's `DeltaActions` before `Normalize`): the batch targets are
//! `a_{t+k} - s_t` on the masked dims, the action stats are fitted on such chunks, and the
//! record a checkpoint carries says so.

mod support;

use strata_data::sampler::{SamplerConfig, UniformConfig};
use strata_data::stats::ClipNorm;
use strata_models::processing::ProcessingRecord;
use strata_train::data::{DataConfig, TrainData};
use strata_train::labels::WeakLabeler;

const GEO_DIM: usize = 16;

#[test]
fn delta_targets_stats_and_record() {
    let dir = tempfile::tempdir().unwrap();
    let (oracle, tok) = support::synthetic_dataset(dir.path(), 4, 6, 5, GEO_DIM);
    let pi0 = support::pi0_cfg(4);
    let strata = support::strata_cfg(GEO_DIM);
    let data = |delta: usize| {
        let cfg = DataConfig {
            sampler: SamplerConfig::Uniform(UniformConfig {
                dev_fraction: 0.25,
                split_seed: 1,
            }),
            delta_action_dims: delta,
            ..DataConfig::default()
        };
        TrainData::new(
            &dir.path().join("data"),
            &cfg,
            &pi0,
            &strata,
            &tok,
            &oracle,
            WeakLabeler::new(None),
        )
    };
    let abs = data(0).unwrap();
    let rel = data(2).unwrap();
    assert_eq!(abs.processing_record().delta_action_dims, 0);
    assert_eq!(
        rel.processing_record(),
        ProcessingRecord {
            delta_action_dims: 2,
            max_token_len: 48,
            state_clip: true,
            camera_resolution: Some([32, 32]),
        }
    );

    // The stats: every real chunk entry of the train episodes, relative to its anchor's state.
    let ds = rel.episodes().dataset();
    let h = pi0.chunk_size;
    let mut rows: Vec<Vec<f32>> = Vec::new();
    for &ep in rel.episodes().sampler().train_episodes() {
        let len = ds.episodes()[ep].length;
        for t in 0..len {
            let s = ds.state(ep, t).unwrap();
            for k in 0..h.min(len - t) {
                let mut a = ds.action(ep, t + k).unwrap().to_vec();
                a[0] -= s[0];
                a[1] -= s[1];
                rows.push(a);
            }
        }
    }
    let want = ClipNorm::fit(&rows.iter().map(Vec::as_slice).collect::<Vec<_>>()).unwrap();
    assert_eq!(rel.action_norm, want);
    assert_ne!(rel.action_norm, abs.action_norm);
    assert_eq!(rel.state_norm, abs.state_norm, "the state is not touched");

    // The targets: delta first, then the (delta) normalization; padding repeats the last action.
    let ep = rel.episodes().sampler().train_episodes()[0];
    let t = 3;
    let batch = rel.batch(&[(ep, t)]).unwrap();
    let got: Vec<Vec<f32>> = batch.actions.squeeze(0).unwrap().to_vec2().unwrap();
    let s = ds.state(ep, t).unwrap();
    let (chunk, _) = ds.action_chunk(ep, t, h).unwrap();
    for (k, mut a) in chunk.into_iter().enumerate() {
        a[0] -= s[0];
        a[1] -= s[1];
        assert_eq!(got[k], rel.action_norm.apply(&a).unwrap(), "entry {k}");
    }
    let abs_batch = abs.batch(&[(ep, t)]).unwrap();
    let abs_got: Vec<Vec<f32>> = abs_batch.actions.squeeze(0).unwrap().to_vec2().unwrap();
    let (chunk, _) = ds.action_chunk(ep, t, h).unwrap();
    assert_eq!(abs_got[0], abs.action_norm.apply(&chunk[0]).unwrap());

    // A mask wider than the data is refused with the dataset named.
    let err = data(4).err().unwrap().to_string();
    assert!(
        err.contains("delta_action_dims 4") && err.contains("data"),
        "{err}"
    );
}
