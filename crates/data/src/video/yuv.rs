//! YUV 4:2:0 → RGB24 as lerobot's decoders get it from FFmpeg's swscale.
//!
//! lerobot decodes with torchcodec (default) or pyav; both hand the decoded `yuv420p` frame to
//! swscale with `SWS_BILINEAR` at the same size, which takes swscale's unscaled special path
//! (`libswscale/yuv2rgb.c`): each chroma sample is *replicated* over its 2×2 luma block (no
//! interpolation), with the matrix torchcodec picks from the frame's colour space
//! (`sws_getCoefficients(frame->colorspace)`, `FFMPEGCommon.cpp`: BT.709 when the stream says
//! BT.709, BT.601 for unspecified — LeRobot's own files — and BT.601/470BG/SMPTE 170M) and the
//! range swscale assumes for `yuv420p`: limited (16–235 luma, 16–240 chroma). torchcodec does not
//! pass a full-range flag to swscale (`src_range` stays the pixel format's default), so a stream
//! tagged full range still converts as limited there; we do the same, and so does our ffmpeg-next
//! path. (The ffmpeg CLI's `scale` filter honours a full-range tag; FFmpeg-made LeRobot videos
//! are untagged, limited range, where all of them agree.)
//!
//! Arithmetic: swscale's x86 unscaled converter (`libswscale/x86/yuv_2_rgb.asm`, used by FFmpeg
//! on every x86-64 CPU with SSSE3), reproduced in scalar code: 16-bit coefficients derived as
//! `ff_yuv2rgb_c_init_tables` derives them (`libswscale/yuv2rgb.c`), samples scaled by 8, and
//! `pmulhw`'s truncating `(a·b) >> 16`. On this machine that gives FFmpeg's rgb24 bit for bit
//! (measured by `strata bench video`, README "Video").

/// A YUV→RGB matrix as swscale's `ff_yuv2rgb_coeffs` rows: V→R, U→B, U→G, V→G, ×65536, for
/// limited range (`libswscale/yuv2rgb.c`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Matrix([i64; 4]);

impl Matrix {
    /// BT.601 / SMPTE 170M / BT.470BG, and swscale's default for unspecified streams.
    pub const BT601: Matrix = Matrix([104597, 132201, 25675, 53279]);
    pub const BT709: Matrix = Matrix([117489, 138438, 13975, 34925]);
    pub const FCC: Matrix = Matrix([104448, 132798, 24759, 53109]);
    pub const SMPTE240M: Matrix = Matrix([117579, 136230, 16907, 35559]);
    pub const BT2020: Matrix = Matrix([110013, 140363, 12277, 42626]);
}

/// The converter's 16-bit coefficients (swscale's `yCoeff`, `vrCoeff`, ... and `yOffset`).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Coefficients {
    y: i32,
    y_offset: i32,
    vr: i32,
    ub: i32,
    ug: i32,
    vg: i32,
}

impl Coefficients {
    /// `full_range = false`: Y in 16..235 and chroma in 16..240 are stretched to 0..255.
    pub fn new(m: Matrix, full_range: bool) -> Self {
        let [mut crv, mut cbu, mut cgu, mut cgv] = [m.0[0], m.0[1], -m.0[2], -m.0[3]];
        let (cy, oy) = if full_range {
            for c in [&mut crv, &mut cbu, &mut cgu, &mut cgv] {
                *c = *c * 224 / 255;
            }
            (1i64 << 16, 0i64)
        } else {
            ((1i64 << 16) * 255 / 219, 16i64 << 16)
        };
        // swscale's roundToInt16: the 16.16 value × 2^13 (or × 2^3 for the offset), rounded.
        let round = |v: i64| ((v + (1 << 15)) >> 16) as i32;
        Coefficients {
            y: round(cy << 13),
            y_offset: round(oy << 3),
            vr: round(crv << 13),
            ub: round(cbu << 13),
            ug: round(cgu << 13),
            vg: round(cgv << 13),
        }
    }
}

/// `pmulhw`: the high half of a 16×16-bit signed product.
#[inline(always)]
fn mulhi(a: i32, b: i32) -> i32 {
    (a * b) >> 16
}

/// Converts 8-bit 4:2:0 planes (`strides[0]` for Y, `strides[1]` for U and V) of a `width ×
/// height` picture to packed RGB24, chroma replicated over each 2×2 block.
pub(crate) fn i420_to_rgb(
    planes: [&[u8]; 3],
    strides: [usize; 2],
    width: usize,
    height: usize,
    k: Coefficients,
) -> Vec<u8> {
    let mut out = vec![0u8; width * height * 3];
    let [yp, up, vp] = planes;
    for (row, dst) in out.chunks_exact_mut(width * 3).enumerate() {
        let y = &yp[row * strides[0]..row * strides[0] + width];
        let c0 = (row / 2) * strides[1];
        let cw = width.div_ceil(2);
        let (u, v) = (&up[c0..c0 + cw], &vp[c0..c0 + cw]);
        for ((px2, y2), (&u, &v)) in dst
            .chunks_mut(6)
            .zip(y.chunks(2))
            .zip(u.iter().zip(v.iter()))
        {
            let (u, v) = (u as i32 * 8 - 1024, v as i32 * 8 - 1024);
            let r_c = mulhi(v, k.vr);
            let g_c = mulhi(u, k.ug) + mulhi(v, k.vg);
            let b_c = mulhi(u, k.ub);
            for (px, &yy) in px2.chunks_exact_mut(3).zip(y2) {
                let l = mulhi(yy as i32 * 8 - k.y_offset, k.y);
                px[0] = (l + r_c).clamp(0, 255) as u8;
                px[1] = (l + g_c).clamp(0, 255) as u8;
                px[2] = (l + b_c).clamp(0, 255) as u8;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The 16-bit coefficients are swscale's for BT.601 limited range (as `yuv2rgb.c` derives
    /// them: 9539, 13075, 16525, -3209, -6660, offset 128), and black / white / grey land where
    /// they should.
    #[test]
    fn bt601_limited_coefficients_are_swscales() {
        let k = Coefficients::new(Matrix::BT601, false);
        assert_eq!(
            (k.y, k.vr, k.ub, k.ug, k.vg, k.y_offset),
            (9539, 13075, 16525, -3209, -6660, 128)
        );
        let px = |y: u8, u: u8, v: u8| {
            let rgb = i420_to_rgb([&[y, y], &[u], &[v]], [2, 1], 2, 1, k);
            [rgb[0], rgb[1], rgb[2]]
        };
        assert_eq!(px(16, 128, 128), [0, 0, 0]);
        assert_eq!(px(235, 128, 128), [255, 255, 255]);
        assert_eq!(px(126, 128, 128), [128, 128, 128]);
        // Pure red in BT.601 limited: Y 81, U 90, V 240.
        let red = px(81, 90, 240);
        assert!(red[0] >= 253 && red[1] <= 2 && red[2] <= 2, "{red:?}");
    }

    /// Odd sizes: the last column / row reuse the last chroma sample.
    #[test]
    fn odd_sizes_replicate_the_last_chroma_sample() {
        let k = Coefficients::new(Matrix::BT601, false);
        let y = [100u8; 9];
        let u = [128u8, 200, 128, 200];
        let v = [128u8; 4];
        let rgb = i420_to_rgb([&y, &u, &v], [3, 2], 3, 3, k);
        let blue = |x: usize, r: usize| rgb[(r * 3 + x) * 3 + 2];
        assert_eq!(blue(2, 0), blue(2, 2));
        assert!(blue(2, 0) > blue(0, 0));
    }
}
