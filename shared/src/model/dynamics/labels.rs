//! Initial cluster labels for EM, from a tiny seeded generator.
//!
//! The reference draws i.i.d. uniform labels from numpy's global RNG. Every cluster then starts
//! at nearly the global mean with nearly the global covariance, a symmetric saddle point of EM:
//! on well-separated data EM stops there after two or three iterations with all clusters
//! nearly equal (the mixture degenerates into one Gaussian). Two seeded alternatives:
//!
//! - [`nearest_seed_labels`] (the default, [`LabelInit::NearestSeeds`]): K seed points drawn by
//!   k-means++ (D² sampling, on standardised coordinates), each point labelled by its nearest
//!   seed. The clusters start apart, so EM finds the separated components.
//! - [`balanced_labels`] ([`LabelInit::Balanced`]): a shuffled balanced assignment, the
//!   reference's scheme without its empty-cluster risk.
//!
//! To reproduce the reference exactly, pass its labels (`gmm_cidx`) instead.

/// How EM draws its initial labels when it is not warm-started.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LabelInit {
    /// k-means++ seeds, labels by nearest seed (see [`nearest_seed_labels`]).
    #[default]
    NearestSeeds,
    /// A random balanced assignment (see [`balanced_labels`]), like the reference's uniform
    /// labels.
    Balanced,
}

/// SplitMix64 (Steele, Lea and Flood; [`crate::rng::splitmix64`]) as a generator with state.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    /// A generator with the given seed.
    pub fn new(seed: u64) -> Self {
        Self { state: seed }
    }

    /// Where the generator is: [`Self::new`] of it continues the same stream.
    pub fn state(&self) -> u64 {
        self.state
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        crate::rng::splitmix64(&mut self.state)
    }

    /// A uniform index in 0..n (n > 0), by multiply-shift (bias below n / 2⁶⁴).
    pub fn below(&mut self, n: usize) -> usize {
        ((self.next_u64() as u128 * n as u128) >> 64) as usize
    }
}

/// Writes a random balanced assignment of `labels.len()` points to `k` clusters: every cluster
/// gets ⌊N/K⌋ or ⌈N/K⌉ points (so none is empty when N ≥ K), in a uniformly random order.
pub fn balanced_labels(labels: &mut [usize], k: usize, rng: &mut SplitMix64) {
    for (i, l) in labels.iter_mut().enumerate() {
        *l = i % k.max(1);
    }
    // Fisher–Yates.
    for i in (1..labels.len()).rev() {
        let j = rng.below(i + 1);
        labels.swap(i, j);
    }
}

/// Labels every point (rows of `points`, (N, D) row-major) by the nearest of K seeds chosen by
/// k-means++: the first uniformly, each next one with probability proportional to its squared
/// distance from the nearest seed so far. Distances are taken on coordinates divided by their
/// standard deviation (state, action and next-state entries have different units).
///
/// Falls back to [`balanced_labels`] if some cluster gets no point (only possible when points
/// repeat, so that fewer than K distinct seeds exist).
pub fn nearest_seed_labels(
    points: &[f64],
    d: usize,
    labels: &mut [usize],
    k: usize,
    rng: &mut SplitMix64,
) {
    let n = labels.len();
    if k <= 1 || n == 0 || d == 0 || points.len() != n * d {
        labels.iter_mut().for_each(|l| *l = 0);
        return;
    }
    let mut scale = vec![0.0; d];
    let mut mean = vec![0.0; d];
    for p in points.chunks_exact(d) {
        for (m, &v) in mean.iter_mut().zip(p) {
            *m += v / n as f64;
        }
    }
    for p in points.chunks_exact(d) {
        for ((s, &v), &m) in scale.iter_mut().zip(p).zip(&mean) {
            *s += (v - m) * (v - m) / n as f64;
        }
    }
    scale
        .iter_mut()
        .for_each(|s| *s = if *s > 0.0 { 1.0 / s.sqrt() } else { 1.0 });
    let distance = |a: &[f64], b: &[f64]| -> f64 {
        a.iter()
            .zip(b)
            .zip(&scale)
            .map(|((x, y), s)| ((x - y) * s).powi(2))
            .sum()
    };
    let mut nearest = vec![f64::INFINITY; n];
    let mut seed = rng.below(n);
    for c in 0..k {
        let s = &points[seed * d..(seed + 1) * d];
        for (i, p) in points.chunks_exact(d).enumerate() {
            let dist = distance(p, s);
            if dist < nearest[i] {
                nearest[i] = dist;
                labels[i] = c;
            }
        }
        if c + 1 == k {
            break;
        }
        let total: f64 = nearest.iter().sum();
        if total <= 0.0 {
            break;
        }
        let target = (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64 * total;
        let mut acc = 0.0;
        seed = n - 1;
        for (i, &dist) in nearest.iter().enumerate() {
            acc += dist;
            if acc > target && dist > 0.0 {
                seed = i;
                break;
            }
        }
    }
    let mut used = vec![false; k];
    labels.iter().for_each(|&l| used[l] = true);
    if used.iter().any(|u| !u) {
        balanced_labels(labels, k, rng);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn balanced_and_reproducible() {
        let mut a = vec![0; 103];
        let mut b = vec![0; 103];
        balanced_labels(&mut a, 10, &mut SplitMix64::new(7));
        balanced_labels(&mut b, 10, &mut SplitMix64::new(7));
        assert_eq!(a, b);
        let mut counts = [0usize; 10];
        for &l in &a {
            counts[l] += 1;
        }
        assert!(counts.iter().all(|&c| c == 10 || c == 11));
    }

    #[test]
    fn nearest_seeds_separate_two_blobs() {
        // 50 points near 0 and 50 near 10 (in both coordinates): with K = 2 the seeds land in
        // different blobs with high probability; check it for a few seeds.
        let mut points = Vec::new();
        for i in 0..100 {
            let base = if i < 50 { 0.0 } else { 10.0 };
            points.push(base + (i % 7) as f64 * 0.01);
            points.push(base - (i % 5) as f64 * 0.01);
        }
        for seed in 0..5 {
            let mut labels = vec![0; 100];
            nearest_seed_labels(&points, 2, &mut labels, 2, &mut SplitMix64::new(seed));
            assert!(labels[..50].iter().all(|&l| l == labels[0]));
            assert!(labels[50..].iter().all(|&l| l == labels[50]));
            assert_ne!(labels[0], labels[50]);
        }
    }
}
