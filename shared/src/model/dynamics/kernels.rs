//! The element-wise loops of EM (centring points, weighting them, squared norms), compiled twice:
//! for the baseline target and with AVX2, chosen at run time.
//!
//! Both builds run the same operations in the same order (no FMA contraction, a fixed
//! accumulator layout), so results are bitwise identical on every CPU; AVX2 only makes them
//! wider. These loops are a third of EM's time on the arm cases in the baseline build.

use crate::multiversion::multiversion;

multiversion!(
    /// `out[p·d + j] = points[p·d + j] − mu[j]` for every point p (d = `mu.len()`).
    pub(crate) fn centre(points: &[f64], mu: &[f64], out: &mut [f64])
        => centre_body, ["avx2" => centre_avx2]
);

#[inline(always)]
fn centre_body(points: &[f64], mu: &[f64], out: &mut [f64]) {
    let d = mu.len();
    for (col, point) in out.chunks_exact_mut(d).zip(points.chunks_exact(d)) {
        for ((c, &y), &m) in col.iter_mut().zip(point).zip(mu) {
            *c = y - m;
        }
    }
}

multiversion!(
    /// `out[p·d + j] = √weights[p] · (points[p·d + j] − mu[j])` for every point p.
    pub(crate) fn centre_weighted(points: &[f64], mu: &[f64], weights: &[f64], out: &mut [f64])
        => centre_weighted_body, ["avx2" => centre_weighted_avx2]
);

#[inline(always)]
fn centre_weighted_body(points: &[f64], mu: &[f64], weights: &[f64], out: &mut [f64]) {
    let d = mu.len();
    for ((col, point), &w) in out
        .chunks_exact_mut(d)
        .zip(points.chunks_exact(d))
        .zip(weights)
    {
        let s = w.sqrt();
        for ((c, &y), &m) in col.iter_mut().zip(point).zip(mu) {
            *c = s * (y - m);
        }
    }
}

multiversion!(
    /// `out[p] = (base − ½ ‖z_p‖²) + offset` for the columns z_p (length d) of `white`.
    pub(crate) fn log_density_from_white(
        white: &[f64],
        d: usize,
        base: f64,
        offset: f64,
        out: &mut [f64],
    )
        => log_density_body, ["avx2" => log_density_avx2]
);

#[inline(always)]
fn log_density_body(white: &[f64], d: usize, base: f64, offset: f64, out: &mut [f64]) {
    for (o, col) in out.iter_mut().zip(white.chunks_exact(d)) {
        *o = base - 0.5 * squared_norm(col) + offset;
    }
}

/// Σ v², with eight independent accumulators (so it pipelines and vectorises).
#[inline(always)]
fn squared_norm(v: &[f64]) -> f64 {
    let mut acc = [0.0; 8];
    let chunks = v.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for (a, &x) in acc.iter_mut().zip(c) {
            *a += x * x;
        }
    }
    let mut tail = 0.0;
    for &x in rest {
        tail += x * x;
    }
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7])) + tail
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kernels_match_their_definitions() {
        let d = 11;
        let points: Vec<f64> = (0..d * 7).map(|i| (i as f64 * 0.37).sin()).collect();
        let mu: Vec<f64> = (0..d).map(|i| i as f64 * 0.1).collect();
        let weights: Vec<f64> = (0..7).map(|i| 0.1 + i as f64).collect();
        let mut out = vec![0.0; d * 7];
        centre(&points, &mu, &mut out);
        for p in 0..7 {
            for j in 0..d {
                assert_eq!(out[p * d + j], points[p * d + j] - mu[j]);
            }
        }
        centre_weighted(&points, &mu, &weights, &mut out);
        for p in 0..7 {
            for j in 0..d {
                let want = weights[p].sqrt() * (points[p * d + j] - mu[j]);
                assert_eq!(out[p * d + j], want);
            }
        }
        let mut dens = vec![0.0; 7];
        log_density_from_white(&points, d, 1.5, -0.25, &mut dens);
        for p in 0..7 {
            let sq: f64 = points[p * d..(p + 1) * d].iter().map(|x| x * x).sum();
            assert!((dens[p] - (1.5 - 0.5 * sq - 0.25)).abs() < 1e-14);
        }
    }
}
