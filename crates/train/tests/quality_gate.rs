//! Quality-gated geometry in training (paper lines 894–897 and 922–923): VGGT runs only on
//! frames that pass the image-quality gate q ≥ τ_q, a gated frame's memory is zeros, and its α
//! is 0 also while the router warm-up forces α to 1.

mod support;

use std::cell::Cell;

use candle_core::Tensor;
use strata_models::Result;
use strata_train::forward::{loss, Gate, GATE_LOSS_WEIGHT};
use strata_train::params::Stage;
use strata_train::synthetic::OracleGeometry;
use strata_vla::GeometryExpert;

const GEO_DIM: usize = 16;

/// The synthetic task's geometry, counting its calls.
struct Counting<'a> {
    inner: &'a OracleGeometry,
    calls: Cell<usize>,
}

impl GeometryExpert for Counting<'_> {
    fn encode_views(&self, views: &[Tensor]) -> Result<Tensor> {
        self.calls.set(self.calls.get() + 1);
        self.inner.encode_views(views)
    }

    fn dim(&self) -> usize {
        self.inner.dim()
    }
}

#[test]
fn vggt_runs_only_on_frames_that_pass_the_quality_gate() {
    let dir = tempfile::tempdir().unwrap();
    let (oracle, tok) = support::synthetic_dataset(dir.path(), 2, 6, 2, GEO_DIM);
    let pi0 = support::pi0_cfg(4);
    let items: Vec<(usize, usize)> = (0..6).map(|t| (0, t)).collect();
    // τ_q = 0: every frame passes; τ_q above the largest possible score (1): none does.
    for (tau_q, vggt_calls) in [(0.0, 6), (1.01, 1)] {
        let mut strata = support::strata_cfg(GEO_DIM);
        strata.router.tau_q = tau_q;
        let expert = Counting {
            inner: &oracle,
            calls: Cell::new(0),
        };
        let data = support::uniform_data(dir.path(), &tok, &strata, None, &expert);
        let batch = data.batch(&items).unwrap();
        // Gated: VGGT ran once, only to learn the memory's shape.
        assert_eq!(expert.calls.get(), vggt_calls, "τ_q = {tau_q}");
        let zero = batch
            .memory
            .abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
            == 0.0;
        assert_eq!(zero, tau_q > 1.0, "τ_q = {tau_q}: memories zero?");

        let store = support::store(pi0.clone(), strata.clone(), 0.05, false, 3);
        let model = store.build(Stage::One).unwrap();
        let b = items.len();
        let noise = Tensor::zeros(
            (b, batch.actions.dim(1).unwrap(), 4),
            candle_core::DType::F32,
            &candle_core::Device::Cpu,
        )
        .unwrap();
        let time = Tensor::full(0.5f32, b, &candle_core::Device::Cpu).unwrap();
        let out = loss(
            &model,
            &batch,
            Gate::Forced(1.0),
            &noise,
            &time,
            GATE_LOSS_WEIGHT,
            None,
        )
        .unwrap();
        let alpha: Vec<f32> = out.alpha.to_vec1().unwrap();
        let want = if tau_q > 1.0 { 0.0 } else { 1.0 };
        assert!(
            alpha.iter().all(|&a| a == want),
            "τ_q = {tau_q}: forced α {alpha:?}"
        );
    }
}
