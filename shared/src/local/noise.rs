//! Exploration noise for a rollout [GPS]: ξ ~ N(0, I) per step and action dimension, smoothed
//! over time by a Gaussian filter (σ steps), then renormalised to unit empirical variance per
//! dimension, so actions stay temporally correlated without losing their scale.

use crate::rng::Rng;

/// The 1-D Gaussian filter of scipy's `gaussian_filter1d` (mode "reflect", truncate 4σ),
/// applied to `x` in place with `scratch` of the same length.
pub fn gaussian_filter_reflect(x: &mut [f64], sigma: f64, scratch: &mut Vec<f64>) {
    let n = x.len();
    if n == 0 || sigma <= 0.0 {
        return;
    }
    let radius = (4.0 * sigma + 0.5) as isize;
    let weights: Vec<f64> = (-radius..=radius)
        .map(|k| (-0.5 * (k as f64 / sigma).powi(2)).exp())
        .collect();
    let total: f64 = weights.iter().sum();
    scratch.clear();
    scratch.extend_from_slice(x);
    let period = 2 * n as isize;
    for (i, out) in x.iter_mut().enumerate() {
        let mut acc = 0.0;
        for (w, k) in weights.iter().zip(-radius..=radius) {
            // Reflect about the edges including the edge sample: d c b a | a b c d | d c b a.
            let mut j = (i as isize + k).rem_euclid(period);
            if j >= n as isize {
                j = period - 1 - j;
            }
            acc += w * scratch[j as usize];
        }
        *out = acc / total;
    }
}

/// Fills `out` (T × dU, row-major) with smoothed, renormalised standard-normal noise drawn from
/// `rng`. `sigma` is the filter width in steps (0 leaves white noise).
pub fn smoothed_noise(rng: &mut Rng, t: usize, du: usize, sigma: f64, out: &mut [f64]) {
    assert_eq!(out.len(), t * du, "noise buffer must be T × dU");
    rng.fill_normal(out);
    if sigma <= 0.0 || t < 2 {
        return;
    }
    let mut column = vec![0.0; t];
    let mut scratch = Vec::with_capacity(t);
    for j in 0..du {
        for (s, c) in column.iter_mut().enumerate() {
            *c = out[s * du + j];
        }
        gaussian_filter_reflect(&mut column, sigma, &mut scratch);
        let mean = column.iter().sum::<f64>() / t as f64;
        let var = column.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / t as f64;
        let scale = if var > 0.0 { 1.0 / var.sqrt() } else { 1.0 };
        for (s, c) in column.iter().enumerate() {
            out[s * du + j] = c * scale;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn filter_matches_scipy() {
        // scipy.ndimage.gaussian_filter1d(x, 2.0) (scipy 1.x, mode="reflect", truncate=4.0).
        let mut x = vec![
            0.3, -1.2, 2.5, 0.0, 0.7, -0.4, 1.1, -2.0, 0.9, 0.2, -0.6, 1.4,
        ];
        let want = [
            0.24320510363966108,
            0.3212034861596742,
            0.40595792617387394,
            0.41773775156195436,
            0.33212512798839,
            0.18963961064366874,
            0.06008275968134108,
            0.0036855862636436254,
            0.04508786585429109,
            0.16511077058683676,
            0.30908447032999486,
            0.4070795411166702,
        ];
        gaussian_filter_reflect(&mut x, 2.0, &mut Vec::new());
        for (a, b) in x.iter().zip(want) {
            assert!((a - b).abs() < 1e-14, "{a} vs {b}");
        }
    }

    #[test]
    fn smoothed_noise_has_unit_variance_and_correlation() {
        let (t, du) = (100, 3);
        let mut out = vec![0.0; t * du];
        let mut lag1 = 0.0;
        let mut count = 0.0;
        for seed in 0..50 {
            smoothed_noise(&mut Rng::new(seed), t, du, 2.0, &mut out);
            for j in 0..du {
                let col: Vec<f64> = (0..t).map(|s| out[s * du + j]).collect();
                let mean = col.iter().sum::<f64>() / t as f64;
                let var = col.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / t as f64;
                assert!((var - 1.0).abs() < 1e-12, "renormalised variance {var}");
                lag1 += (1..t)
                    .map(|s| (col[s] - mean) * (col[s - 1] - mean))
                    .sum::<f64>()
                    / (t - 1) as f64;
                count += 1.0;
            }
        }
        // A Gaussian kernel of σ = 2 gives lag-1 autocorrelation exp(-1/(4σ²)) ≈ 0.94 for
        // white input; finite-length estimates sit a little lower.
        let rho = lag1 / count;
        assert!(rho > 0.85 && rho < 0.97, "lag-1 autocorrelation {rho}");
        // Deterministic per seed.
        let mut a = vec![0.0; t * du];
        let mut b = vec![0.0; t * du];
        smoothed_noise(&mut Rng::new(9), t, du, 2.0, &mut a);
        smoothed_noise(&mut Rng::new(9), t, du, 2.0, &mut b);
        assert_eq!(a, b);
    }
}
