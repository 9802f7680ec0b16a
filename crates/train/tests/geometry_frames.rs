//! The geometry expert sees in training what it sees at serving (issue 15): the frames an
//! openpi client sends, `resize_with_pad` to 224 — not the recorded frames as they are.

mod support;

use std::cell::RefCell;

use candle_core::{DType, Device, Tensor};
use strata_models::processing::resize_with_pad;
use strata_models::Result;
use strata_vla::GeometryExpert;

const GEO_DIM: usize = 16;

/// Keeps the views it is given.
struct Recording(RefCell<Vec<Tensor>>);

impl GeometryExpert for Recording {
    fn encode_views(&self, views: &[Tensor]) -> Result<Tensor> {
        self.0.borrow_mut().extend(views.iter().cloned());
        Ok(Tensor::zeros((1, 4, GEO_DIM), DType::F32, &Device::Cpu)?)
    }

    fn dim(&self) -> usize {
        GEO_DIM
    }
}

#[test]
fn the_expert_gets_the_frames_a_client_sends() {
    let dir = tempfile::tempdir().unwrap();
    let (_, tok) = support::synthetic_dataset(dir.path(), 2, 4, 1, GEO_DIM);
    let mut strata = support::strata_cfg(GEO_DIM);
    strata.router.tau_q = 0.0;
    let mut seen = Vec::new();
    for resize in [None, Some(224)] {
        let expert = Recording(RefCell::new(Vec::new()));
        let data = support::uniform_data(dir.path(), &tok, &strata, resize, &expert);
        data.batch(&[(0, 1)]).unwrap();
        let views = expert.0.into_inner();
        assert!(!views.is_empty());
        seen.push(views);
    }
    let (raw, sent) = (&seen[0], &seen[1]);
    for (r, s) in raw.iter().zip(sent) {
        assert_eq!(r.dims(), [32, 32, 3], "the recorded frame");
        assert_eq!(s.dims(), [224, 224, 3]);
        assert_eq!(s.dtype(), DType::U8, "uint8 HWC, as a client sends it");
        let want = (resize_with_pad(r, 224, 224).unwrap() * 255.0)
            .unwrap()
            .round()
            .unwrap()
            .to_dtype(DType::U8)
            .unwrap()
            .permute((1, 2, 0))
            .unwrap();
        let same = want
            .eq(s)
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap()
            .mean_all()
            .unwrap();
        assert_eq!(
            same.to_scalar::<f32>().unwrap(),
            1.0,
            "not openpi's resize_with_pad"
        );
    }
}
