//! Thin, checked wrappers over the `gemm` crate for f32 row-major operands given by strides:
//! [`gemm_into`] (a fresh or bias-filled output, over the machine's threads; [`super::Linear`]
//! and its backward) and [`gemm_f32`] (into a caller's block, on one thread; the blocked CPU
//! attention). Both end in one `unsafe` call, [`gemm_raw`], that checks the extents first.

/// `Parallelism` for a GEMM over the whole machine, as candle's matmul picks it.
fn gemm_parallelism() -> gemm::Parallelism {
    let threads = candle_core::utils::get_num_threads();
    if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    }
}

/// A row-major `[rows, cols]` view of a slice by its (row, column) strides, for [`gemm_into`].
#[derive(Clone, Copy)]
pub(super) struct Mat<'a> {
    pub(super) data: &'a [f32],
    pub(super) rs: usize,
    pub(super) cs: usize,
}

impl<'a> Mat<'a> {
    /// `data` viewed with row stride `rs` and column stride `cs`.
    pub(super) fn new(data: &'a [f32], rs: usize, cs: usize) -> Self {
        Self { data, rs, cs }
    }
}

/// `dst[m, n] (+)= lhs[m, k] · rhs[k, n]` over the machine's threads into a fresh (or, with
/// `init`, pre-filled) m·n buffer; nothing is zero-filled first.
pub(super) fn gemm_into(
    m: usize,
    n: usize,
    k: usize,
    lhs: Mat,
    rhs: Mat,
    init: Option<Vec<f32>>,
) -> Vec<f32> {
    let read_dst = init.is_some();
    let mut y = init.unwrap_or_default();
    assert!(!read_dst || y.len() == m * n, "gemm_into: init is not m·n");
    if k == 0 || m == 0 || n == 0 {
        // Nothing for the GEMM to sum: the product is zero.
        y.resize(m * n, 0.0);
        return y;
    }
    y.reserve_exact(m * n - y.len());
    // SAFETY: y's buffer holds m·n elements of capacity, initialised when read_dst; the GEMM
    // writes all of them (m, n, k > 0) before the length is set.
    unsafe {
        gemm_raw(
            (m, n, k),
            (y.as_mut_ptr(), m * n, n),
            read_dst,
            lhs,
            rhs,
            gemm_parallelism(),
        );
        y.set_len(m * n);
    }
    y
}

/// `dst[m, n] = lhs[m, k] · rhs[k, n]` on this thread; dst rows are `dst_rs` apart.
pub(super) fn gemm_f32(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    dst_rs: usize,
    lhs: Mat,
    rhs: Mat,
) {
    if k == 0 {
        // An empty sum.
        dst.chunks_mut(dst_rs.max(1))
            .take(m)
            .for_each(|row| row[..n].fill(0.0));
        return;
    }
    // SAFETY: dst is a live, exclusive slice of dst.len() elements.
    unsafe {
        gemm_raw(
            (m, n, k),
            (dst.as_mut_ptr(), dst.len(), dst_rs),
            false,
            lhs,
            rhs,
            gemm::Parallelism::None,
        )
    }
}

/// `dst[m, n] (+)= lhs[m, k] · rhs[k, n]` (added to dst's contents with `read_dst`), dst
/// rows `dst_rs` apart with unit column stride. Checks that the operands and dst cover their
/// strided extents.
///
/// # Safety
/// `dst` must be valid for writes of `dst_len` f32s (and reads, initialised, with `read_dst`)
/// and alias neither operand.
unsafe fn gemm_raw(
    (m, n, k): (usize, usize, usize),
    (dst, dst_len, dst_rs): (*mut f32, usize, usize),
    read_dst: bool,
    lhs: Mat,
    rhs: Mat,
    parallelism: gemm::Parallelism,
) {
    if m == 0 || n == 0 || k == 0 {
        // Empty product: gemm would not touch dst, or (k = 0) would scale it by alpha.
        assert!(m == 0 || n == 0, "gemm_raw: k = 0 with a non-empty output");
        return;
    }
    let extent =
        |rows: usize, cols: usize, rs: usize, cs: usize| (rows - 1) * rs + (cols - 1) * cs + 1;
    assert!(
        dst_len >= extent(m, n, dst_rs, 1),
        "gemm_raw: dst too short"
    );
    assert!(
        lhs.data.len() >= extent(m, k, lhs.rs, lhs.cs),
        "gemm_raw: lhs too short"
    );
    assert!(
        rhs.data.len() >= extent(k, n, rhs.rs, rhs.cs),
        "gemm_raw: rhs too short"
    );
    // SAFETY: every strided element read or written lies inside the checked extents; dst's
    // validity and non-aliasing are the caller's contract.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_rs as isize,
            read_dst,
            lhs.data.as_ptr(),
            lhs.cs as isize,
            lhs.rs as isize,
            rhs.data.as_ptr(),
            rhs.cs as isize,
            rhs.rs as isize,
            1f32,
            1f32,
            false,
            false,
            false,
            parallelism,
        )
    }
}
