//! π0's attention masks: the block mask from per-token pad and block-start flags
//! (`make_att_2d_masks`) and its additive form.

use candle_core::{DType, Tensor};

use crate::Result;

/// The additive mask value of the official code (`-2.3819763e38`).
pub const ATTENTION_MASK_VALUE: f32 = -2.381_976_3e38;

/// `make_att_2d_masks`: query q sees key k iff `cumsum(att)[k] ≤ cumsum(att)[q]` and both are
/// real tokens. `[B, L]` f32 → `[B, L, L]` u8.
///
/// `att[i] = 1` starts a new block at token i; a token sees every token of its own block and of
/// the blocks before it. Worked examples (every token real; tested below):
///
/// - `att = [1, 1, 1, 1]`: every token is its own block — plain causal attention.
/// - `att = [0, 0, 0, 1, 1, 1]`: the first three tokens form one block and see each other (a
///   bidirectional prefix); the last three are causal after it. A leading 1 would not change
///   anything.
/// - `att = [1, 0, 1, 0, 1, 0, 0, 1, 0, 0]`: four blocks of 2, 2, 3 and 3 tokens, each seeing
///   itself and the blocks before.
/// - π0's joint sequence: the prefix (image and language tokens) is all 0 — one bidirectional
///   block that no suffix token is part of, so the prefix never sees the suffix — and the
///   suffix is `[1, 1, 0, …, 0]`: the state token is a block, the action tokens one more block
///   that sees the state and the prefix.
///
/// A pad token (`pad = 0`) sees nothing and is seen by no token.
pub fn att_2d(pad: &Tensor, att: &Tensor) -> Result<Tensor> {
    let cum = att.cumsum(1)?;
    let (b, l) = cum.dims2()?;
    let keys = cum.unsqueeze(1)?.broadcast_as((b, l, l))?;
    let queries = cum.unsqueeze(2)?.broadcast_as((b, l, l))?;
    let causal = keys.le(&queries)?;
    let pad = pad.ne(0f32)?;
    let pad2 = pad
        .unsqueeze(1)?
        .broadcast_as((b, l, l))?
        .mul(&pad.unsqueeze(2)?.broadcast_as((b, l, l))?)?;
    Ok(causal.mul(&pad2)?)
}

/// Boolean mask (u8 or f32, non-zero = attend) → additive f32 mask (0 / `ATTENTION_MASK_VALUE`).
pub fn additive_mask(allowed: &Tensor) -> Result<Tensor> {
    let allowed = allowed.ne(0f32)?;
    let zeros = Tensor::zeros(allowed.shape(), DType::F32, allowed.device())?;
    let neg = Tensor::full(ATTENTION_MASK_VALUE, allowed.shape(), allowed.device())?;
    Ok(allowed.where_cond(&zeros, &neg)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn mask(pad: &[f32], att: &[f32]) -> Vec<Vec<u8>> {
        let l = att.len();
        let t = |v: &[f32]| Tensor::from_vec(v.to_vec(), (1, l), &Device::Cpu).unwrap();
        let m = att_2d(&t(pad), &t(att)).unwrap();
        m.squeeze(0).unwrap().to_vec2::<u8>().unwrap()
    }

    /// Rows are queries, columns keys, `1` = may attend.
    fn rows(text: &[&str]) -> Vec<Vec<u8>> {
        text.iter()
            .map(|r| r.bytes().map(|b| (b == b'1') as u8).collect())
            .collect()
    }

    #[test]
    fn the_documented_examples() {
        let all = |n: usize| vec![1f32; n];
        let causal = rows(&["1000", "1100", "1110", "1111"]);
        assert_eq!(mask(&all(4), &[1.0, 1.0, 1.0, 1.0]), causal);
        let prefix_lm = rows(&["111000", "111000", "111000", "111100", "111110", "111111"]);
        assert_eq!(mask(&all(6), &[0.0, 0.0, 0.0, 1.0, 1.0, 1.0]), prefix_lm);
        assert_eq!(mask(&all(6), &[1.0, 0.0, 0.0, 1.0, 1.0, 1.0]), prefix_lm);
        let blocks = rows(&[
            "1100000000",
            "1100000000",
            "1111000000",
            "1111000000",
            "1111111000",
            "1111111000",
            "1111111000",
            "1111111111",
            "1111111111",
            "1111111111",
        ]);
        let att = [1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0];
        assert_eq!(mask(&all(10), &att), blocks);
        // π0: two prefix tokens, then the state and two action tokens.
        let pi0 = rows(&["11000", "11000", "11100", "11111", "11111"]);
        assert_eq!(mask(&all(5), &[0.0, 0.0, 1.0, 1.0, 0.0]), pi0);
        // The second prefix token is padding: its row and column are empty.
        let padded = rows(&["10000", "00000", "10100", "10111", "10111"]);
        assert_eq!(
            mask(&[1.0, 0.0, 1.0, 1.0, 1.0], &[0.0, 0.0, 1.0, 1.0, 0.0]),
            padded
        );
    }

    #[test]
    fn additive_form_is_zero_or_the_official_value() {
        let allowed = Tensor::new(&[[1u8, 0]], &Device::Cpu).unwrap();
        let m: Vec<Vec<f32>> = additive_mask(&allowed).unwrap().to_vec2().unwrap();
        assert_eq!(m, [[0.0, ATTENTION_MASK_VALUE]]);
    }
}
