//! Small dense helpers on faer views: Cholesky with a diagonal-jitter fallback, log-sum-exp.

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::{
    LltRegularization, cholesky_in_place, cholesky_in_place_scratch,
};
use faer::{MatMut, Par};

/// Reusable scratch memory for Cholesky factorisations of matrices up to a fixed dimension.
pub(crate) struct CholeskyScratch {
    dim: usize,
    buf: MemBuffer,
}

impl CholeskyScratch {
    pub(crate) fn new(dim: usize) -> Self {
        Self {
            dim,
            buf: MemBuffer::new(cholesky_in_place_scratch::<f64>(
                dim,
                Par::Seq,
                Default::default(),
            )),
        }
    }

    fn ensure(&mut self, dim: usize) {
        if dim > self.dim {
            *self = Self::new(dim);
        }
    }

    /// Factors the symmetric `a` (dim × dim, column-major, only the lower triangle is read) into
    /// its lower Cholesky factor, written to `l` (upper triangle zeroed).
    ///
    /// If `a` is not numerically positive definite, adds a growing multiple of I to `a` itself
    /// (10⁻⁶ · max(1, mean diagonal) · 10^k, k = 0 … 11) and retries, so that `a` and `l` stay
    /// consistent. Returns the number of jitter steps taken, or `None` if all failed (or `a`
    /// holds a non-finite entry).
    pub(crate) fn factor_with_jitter(
        &mut self,
        a: &mut [f64],
        l: &mut [f64],
        dim: usize,
    ) -> Option<usize> {
        self.ensure(dim);
        if a.iter().any(|v| !v.is_finite()) {
            return None;
        }
        let mean_diag = (0..dim).map(|i| a[i * dim + i].abs()).sum::<f64>() / dim.max(1) as f64;
        let base = 1e-6 * mean_diag.max(1.0);
        for attempt in 0..13 {
            if attempt > 0 {
                let add = base * 10f64.powi(attempt as i32 - 1);
                for i in 0..dim {
                    a[i * dim + i] += add;
                }
            }
            l.copy_from_slice(a);
            let ok = {
                let view = MatMut::from_column_major_slice_mut(l, dim, dim);
                let stack = MemStack::new(&mut self.buf);
                cholesky_in_place(
                    view,
                    LltRegularization::default(),
                    Par::Seq,
                    stack,
                    Default::default(),
                )
                .is_ok()
            };
            clear_upper_simd_state();
            if ok {
                for j in 1..dim {
                    for i in 0..j {
                        l[j * dim + i] = 0.0;
                    }
                }
                return Some(attempt);
            }
        }
        None
    }
}

/// Sum of log of the diagonal of a column-major dim × dim factor (½ log det of L Lᵀ).
pub(crate) fn half_log_det(l: &[f64], dim: usize) -> f64 {
    (0..dim).map(|i| l[i * dim + i].ln()).sum()
}

/// Below this, exp(x) is subnormal or zero. Terms exp(x − max) with x − max < this are
/// skipped: beside the max term (exactly 1) they cannot change the sum, and computing them is
/// 10–20× slower than a normal `exp` (glibc's subnormal path).
pub(crate) const EXP_FLUSH: f64 = -708.0;

/// e^x, or 0 where e^x would be subnormal or zero (see [`EXP_FLUSH`]).
#[inline]
pub(crate) fn exp_flushed(x: f64) -> f64 {
    if x < EXP_FLUSH { 0.0 } else { x.exp() }
}

/// log Σ exp(v), stable; −∞ for an empty or all −∞ input (the reference's `logsum`).
pub(crate) fn log_sum_exp(v: impl Iterator<Item = f64> + Clone) -> f64 {
    let max = v.clone().fold(f64::NEG_INFINITY, f64::max);
    let shift = if max == f64::NEG_INFINITY { 0.0 } else { max };
    v.map(|x| exp_flushed(x - shift)).sum::<f64>().ln() + shift
}

/// Copies the lower triangle of the column-major square `a` onto its upper triangle.
pub(crate) fn mirror_lower(a: &mut [f64], dim: usize) {
    for j in 0..dim {
        for i in j + 1..dim {
            a[i * dim + j] = a[j * dim + i];
        }
    }
}

/// Clears the upper halves of the vector registers (`vzeroupper`) after a faer product.
///
/// faer's AVX-512 matrix-product kernels return with the upper register state dirty. On this
/// machine (measured) every later legacy-SSE instruction then pays a transition penalty: glibc's
/// `exp` goes from 4 ns to 145 ns, and our scalar loops slow down likewise, until something
/// executes `vzeroupper`. (faer's triangular solve happens to clear it; its matmul does not.)
/// Calling this after each product keeps the rest of the code at full speed.
#[inline]
pub(crate) fn clear_upper_simd_state() {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx") {
            // SAFETY: AVX is available (checked just above), which is the only requirement of
            // `vzeroupper`; it zeroes bits 128 and up of the vector registers, which hold no
            // live values across this call boundary (the ABI treats them as clobbered).
            unsafe { vzeroupper() }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
unsafe fn vzeroupper() {
    std::arch::x86_64::_mm256_zeroupper();
}
