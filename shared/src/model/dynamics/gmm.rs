//! A Gaussian mixture model over transition points y = [x_t; u_t; x_{t+1}], fitted by EM
//! (the semantics of the reference's `utility/gmm.py`).
//!
//! Points are rows of a flat row-major (N, D) slice; internally that slice is viewed as a
//! column-major D × N faer matrix (one point per column). The E-step factors each Σ_i = L_i L_iᵀ
//! once and whitens all centred points with one product L_i⁻¹ (Y − μ_i 1ᵀ) (a dense matrix
//! product runs about 1.5× faster here than faer's triangular solve, and the points are centred
//! first, so nothing cancels); the M-step is one weighted Gram product per cluster.
//! Responsibilities take one `exp` per (point, cluster). Buffers live in the model and are
//! reused across EM iterations and updates.

use faer::linalg::matmul::matmul;
use faer::linalg::matmul::triangular::{BlockStructure, matmul as triangular_matmul};
use faer::linalg::triangular_inverse::invert_lower_triangular;
use faer::{Accum, MatMut, MatRef, Par};

use super::error::DynamicsError;
use super::kernels::{centre, centre_weighted, log_density_from_white};
use super::labels::{LabelInit, SplitMix64, balanced_labels, nearest_seed_labels};
use super::linalg::{
    CholeskyScratch, clear_upper_simd_state, exp_flushed, half_log_det, log_sum_exp, mirror_lower,
};
use crate::codec::{CodecError, Reader, Writer, corrupt};

/// The identity multiple the reference adds to each cluster covariance at initialisation.
const INIT_REGULARIZATION: f64 = 2e-6;

/// When EM stops on a small change of the log-likelihood ll.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum StopRule {
    /// |ll − ll_prev| < tolerance · |ll_prev| (the default). Equal to [`StopRule::Reference`]
    /// whenever ll_prev > 0, which is the usual case for these high-dimensional, tightly
    /// clustered densities (and true in every reference case); unlike it, it also stops when
    /// ll is negative.
    #[default]
    Relative,
    /// The reference's rule, |ll − ll_prev| < tolerance · ll_prev: never true for ll_prev < 0,
    /// so EM then runs to `max_iterations` unless ll falls.
    Reference,
}

/// EM settings. The defaults are the reference's values, except `stop_rule` (the same as the
/// reference's whenever ll > 0) and `init` (k-means++ seeding instead of uniform labels).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GmmOptions {
    /// Maximum EM iterations (e-steps), 100.
    pub max_iterations: usize,
    /// Relative change of the log-likelihood below which EM stops, 1e-5.
    pub tolerance: f64,
    /// How `tolerance` is applied.
    pub stop_rule: StopRule,
    /// Multiple of I added to each cluster covariance after every M-step, 1e-6.
    pub covariance_regularization: f64,
    /// Keep the previous clusters as the starting point when K and D are unchanged (true).
    pub warm_start: bool,
    /// How random initial labels are drawn (k-means++ nearest seeds; see [`LabelInit`]).
    pub init: LabelInit,
}

impl Default for GmmOptions {
    fn default() -> Self {
        Self {
            max_iterations: 100,
            tolerance: 1e-5,
            stop_rule: StopRule::Relative,
            covariance_regularization: 1e-6,
            warm_start: true,
            init: LabelInit::NearestSeeds,
        }
    }
}

/// Where EM starts when it does not warm-start.
pub enum GmmInit<'a> {
    /// Given labels in 0..K, one per point (for example the reference's `gmm_cidx`). Every
    /// cluster must get at least one point.
    Labels(&'a [usize]),
    /// Labels drawn from this generator by the scheme of [`GmmOptions::init`].
    Random(&'a mut SplitMix64),
}

/// Why EM stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EmStop {
    /// The log-likelihood changed by less than the tolerance.
    Converged,
    /// The log-likelihood fell (the reference stops there too, keeping the last M-step).
    LikelihoodDecreased,
    /// `max_iterations` e-steps (each followed by an M-step) ran.
    MaxIterations,
}

/// What one EM run did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EmReport {
    /// Number of clusters K.
    pub clusters: usize,
    /// Number of points fitted.
    pub points: usize,
    /// E-steps run, the final (stopping) one included: the reference's `gmm_em_esteps`.
    pub esteps: usize,
    /// Log-likelihood at the last e-step.
    pub log_likelihood: f64,
    /// Why EM stopped.
    pub stop: EmStop,
    /// Whether EM started from the previous clusters.
    pub warm_started: bool,
    /// Diagonal-jitter steps needed to keep cluster covariances positive definite (0 normally).
    pub jitter_steps: usize,
}

/// Reused buffers of EM and of density queries.
struct Workspace {
    /// D × N column-major: centred (and weighted) points.
    diff: Vec<f64>,
    /// D × N column-major: whitened points L_i⁻¹ (y − μ_i).
    white: Vec<f64>,
    /// D × D: Cholesky factor scratch.
    factor: Vec<f64>,
    /// N × K column-major: log p(point, cluster), then log responsibilities.
    logobs: Vec<f64>,
    /// N × K column-major: exp(log p(n, i) − max_i), then M-step weights, normalised per
    /// cluster.
    weights: Vec<f64>,
    /// N: log Σ_k p(point, k).
    row_lse: Vec<f64>,
    /// N: max_k log p(point, k), then Σ_k exp(log p(point, k) − max).
    row_max: Vec<f64>,
    row_sum: Vec<f64>,
    /// K: per-cluster scratch.
    col: Vec<f64>,
    /// Point labels at initialisation.
    labels: Vec<usize>,
    chol: CholeskyScratch,
}

/// A Gaussian mixture of K clusters in D dimensions: weights π_i (kept as log-masses), means μ_i
/// and covariances Σ_i, with the Cholesky factor of every Σ_i cached for density queries.
pub struct Gmm {
    d: usize,
    k: usize,
    n_points: usize,
    /// (K, D) row-major.
    mu: Vec<f64>,
    /// (K, D, D) row-major (symmetric, so also column-major).
    sigma: Vec<f64>,
    /// (K).
    logmass: Vec<f64>,
    /// (K, D, D): L_i⁻¹, the inverse of the lower Cholesky factor of each Σ_i, column-major
    /// (upper triangle zero).
    chol_inv: Vec<f64>,
    /// (K): Σ_j log L_jj = ½ log det Σ_i.
    half_logdet: Vec<f64>,
    work: Workspace,
}

impl Default for Gmm {
    fn default() -> Self {
        Self::new()
    }
}

impl std::fmt::Debug for Gmm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Gmm")
            .field("clusters", &self.k)
            .field("dim", &self.d)
            .field("points", &self.n_points)
            .finish_non_exhaustive()
    }
}

impl Gmm {
    /// An empty (unfitted) model.
    pub fn new() -> Self {
        Self {
            d: 0,
            k: 0,
            n_points: 0,
            mu: Vec::new(),
            sigma: Vec::new(),
            logmass: Vec::new(),
            chol_inv: Vec::new(),
            half_logdet: Vec::new(),
            work: Workspace {
                diff: Vec::new(),
                white: Vec::new(),
                factor: Vec::new(),
                logobs: Vec::new(),
                weights: Vec::new(),
                row_lse: Vec::new(),
                row_max: Vec::new(),
                row_sum: Vec::new(),
                col: Vec::new(),
                labels: Vec::new(),
                chol: CholeskyScratch::new(0),
            },
        }
    }

    /// The fitted clusters into a state file ([`crate::codec`]): D, K, the points of the last
    /// fit, μ, Σ, the log-masses and the cached factors (the scratch is not kept).
    pub fn encode(&self, w: &mut Writer) {
        w.u64(self.d as u64);
        w.u64(self.k as u64);
        w.u64(self.n_points as u64);
        for v in [
            &self.mu,
            &self.sigma,
            &self.logmass,
            &self.chol_inv,
            &self.half_logdet,
        ] {
            w.vec(v);
        }
    }

    /// A mixture from [`Self::encode`]'s bytes, of dimension `d` (or unfitted): a warm-started
    /// fit from it takes the same steps as from the one written.
    pub fn decode(r: &mut Reader<'_>, d: usize) -> Result<Self, CodecError> {
        let mut g = Gmm::new();
        let (dim, k) = (r.usize("gmm dimension")?, r.usize("gmm clusters")?);
        if k > 0 && dim != d {
            return Err(corrupt(
                "gmm dimension",
                &format!("{dim}, this config's shapes need {d}"),
            ));
        }
        let Some(kdd) = k.checked_mul(dim).and_then(|kd| kd.checked_mul(dim)) else {
            return Err(corrupt("gmm clusters", &format!("{k} clusters of {dim}")));
        };
        g.n_points = r.usize("gmm points")?;
        g.mu = r.finite_vec("gmm means", k * dim)?;
        g.sigma = r.finite_vec("gmm covariances", kdd)?;
        g.logmass = r.vec("gmm log-masses", Some(k))?;
        g.chol_inv = r.finite_vec("gmm factors", kdd)?;
        g.half_logdet = r.finite_vec("gmm log-determinants", k)?;
        if g.logmass.iter().any(|v| v.is_nan() || *v == f64::INFINITY) {
            return Err(corrupt("gmm log-masses", "entries must be ≤ 0 or −∞"));
        }
        (g.d, g.k) = (dim, k);
        Ok(g)
    }

    /// Whether the model has been fitted.
    pub fn is_fitted(&self) -> bool {
        self.k > 0
    }

    /// Number of clusters K (0 before the first fit).
    pub fn clusters(&self) -> usize {
        self.k
    }

    /// Dimension D of the points.
    pub fn dim(&self) -> usize {
        self.d
    }

    /// Number of points of the last fit.
    pub fn points(&self) -> usize {
        self.n_points
    }

    /// Cluster means μ_i, (K, D) row-major.
    pub fn mu(&self) -> &[f64] {
        &self.mu
    }

    /// Cluster covariances Σ_i, (K, D, D) row-major.
    pub fn sigma(&self) -> &[f64] {
        &self.sigma
    }

    /// Log cluster weights log π_i, (K) (the reference's `logmass`, shape (K, 1)).
    pub fn logmass(&self) -> &[f64] {
        &self.logmass
    }

    /// Runs EM on `data`, (N, D) row-major, with K = `k` clusters.
    ///
    /// Starts from the previous clusters when `options.warm_start` and K and D are unchanged
    /// (then `init` is not used), else from `init`: μ_i the mean of the points labelled i and
    /// Σ_i = (1/K) Σ_{n ∈ i} (y_n − μ_i)(y_n − μ_i)ᵀ + 2·10⁻⁶ I, π_i = 1/K (the reference's
    /// initialisation, whose 1/K instead of 1/N_i we keep). Each iteration: e-step (log-densities
    /// log π_i + log N(y_n; μ_i, Σ_i) via one Cholesky factor per cluster), stop on a falling or
    /// converged log-likelihood, M-step (log-sum-exp responsibilities; π_i; clusters whose mass
    /// is below 10⁻⁴/K are rebooted with uniform weights 1/N; μ_i, Σ_i + 10⁻⁶ I).
    ///
    /// On any error the model is left unfitted (the next fit re-initialises).
    pub fn fit(
        &mut self,
        data: &[f64],
        d: usize,
        k: usize,
        init: GmmInit<'_>,
        options: &GmmOptions,
    ) -> Result<EmReport, DynamicsError> {
        let result = self.fit_inner(data, d, k, init, options);
        if result.is_err() {
            self.k = 0;
            self.d = 0;
            self.n_points = 0;
        }
        result
    }

    fn fit_inner(
        &mut self,
        data: &[f64],
        d: usize,
        k: usize,
        init: GmmInit<'_>,
        options: &GmmOptions,
    ) -> Result<EmReport, DynamicsError> {
        if d == 0 || data.is_empty() || !data.len().is_multiple_of(d) {
            return Err(DynamicsError::Length {
                array: "points",
                layout: format!("(N, D) with D = {d} and N ≥ 1"),
                expected: d.max(1) * (data.len() / d.max(1)).max(1),
                actual: data.len(),
            });
        }
        if k == 0 {
            return Err(DynamicsError::InvalidOption {
                name: "clusters",
                reason: "K must be at least 1",
            });
        }
        if options.max_iterations == 0 {
            return Err(DynamicsError::InvalidOption {
                name: "max_iterations",
                reason: "EM needs at least one iteration",
            });
        }
        let n = data.len() / d;
        let warm = options.warm_start && self.k == k && self.d == d;
        self.resize_work(n, d, k);
        if !warm {
            self.initialize(data, n, d, k, init, options.init)?;
        }
        let mut jitter_steps = 0;
        let mut prev_ll = f64::NEG_INFINITY;
        let mut ll = f64::NAN;
        let mut esteps = 0;
        let mut stop = EmStop::MaxIterations;
        let mut factors_current = false;
        for iteration in 0..options.max_iterations {
            jitter_steps += self.factor_clusters()?;
            factors_current = true;
            self.estep(data, n);
            esteps += 1;
            ll = self.row_log_sums(n);
            if !ll.is_finite() {
                return Err(DynamicsError::EmNotFinite { iteration });
            }
            if ll < prev_ll {
                stop = EmStop::LikelihoodDecreased;
                break;
            }
            let threshold = match options.stop_rule {
                StopRule::Relative => options.tolerance * prev_ll.abs(),
                StopRule::Reference => options.tolerance * prev_ll,
            };
            if (ll - prev_ll).abs() < threshold {
                stop = EmStop::Converged;
                break;
            }
            prev_ll = ll;
            self.mstep(data, n, options.covariance_regularization);
            factors_current = false;
        }
        if !factors_current {
            jitter_steps += self.factor_clusters()?;
        }
        self.n_points = n;
        Ok(EmReport {
            clusters: k,
            points: n,
            esteps,
            log_likelihood: ll,
            stop,
            warm_started: warm,
            jitter_steps,
        })
    }

    fn resize_work(&mut self, n: usize, d: usize, k: usize) {
        let w = &mut self.work;
        w.diff.resize(d * n, 0.0);
        w.white.resize(d * n, 0.0);
        w.factor.resize(d * d, 0.0);
        w.logobs.resize(n * k, 0.0);
        w.weights.resize(n * k, 0.0);
        w.row_lse.resize(n, 0.0);
        w.row_max.resize(n, 0.0);
        w.row_sum.resize(n, 0.0);
        w.col.resize(k, 0.0);
        if self.d != d || self.k != k {
            self.d = d;
            self.k = k;
            self.mu = vec![0.0; k * d];
            self.sigma = vec![0.0; k * d * d];
            self.logmass = vec![0.0; k];
            self.chol_inv = vec![0.0; k * d * d];
            self.half_logdet = vec![0.0; k];
            self.work.chol = CholeskyScratch::new(d);
        }
    }

    fn initialize(
        &mut self,
        data: &[f64],
        n: usize,
        d: usize,
        k: usize,
        init: GmmInit<'_>,
        label_init: LabelInit,
    ) -> Result<(), DynamicsError> {
        let labels = &mut self.work.labels;
        labels.resize(n, 0);
        match init {
            GmmInit::Labels(given) => {
                if given.len() != n {
                    return Err(DynamicsError::Length {
                        array: "labels",
                        layout: format!("one label per point, N = {n}"),
                        expected: n,
                        actual: given.len(),
                    });
                }
                if let Some(p) = given.iter().position(|&l| l >= k) {
                    return Err(DynamicsError::InvalidLabels {
                        reason: format!("label {} of point {p} is not below K = {k}", given[p]),
                    });
                }
                labels.copy_from_slice(given);
            }
            GmmInit::Random(rng) => match label_init {
                LabelInit::NearestSeeds => nearest_seed_labels(data, d, labels, k, rng),
                LabelInit::Balanced => balanced_labels(labels, k, rng),
            },
        }
        let counts = &mut self.work.col;
        counts.iter_mut().for_each(|c| *c = 0.0);
        for &l in labels.iter() {
            counts[l] += 1.0;
        }
        if let Some(i) = counts.iter().position(|&c| c == 0.0) {
            return Err(DynamicsError::InvalidLabels {
                reason: format!("cluster {i} of K = {k} has no point (N = {n})"),
            });
        }
        self.mu.iter_mut().for_each(|v| *v = 0.0);
        for (p, &l) in labels.iter().enumerate() {
            let mu = &mut self.mu[l * d..(l + 1) * d];
            for (m, &y) in mu.iter_mut().zip(&data[p * d..(p + 1) * d]) {
                *m += y;
            }
        }
        for (mu, &c) in self.mu.chunks_exact_mut(d).zip(counts.iter()) {
            mu.iter_mut().for_each(|m| *m /= c);
        }
        for i in 0..k {
            let mu = &self.mu[i * d..(i + 1) * d];
            let mut cols = 0;
            for (p, &l) in labels.iter().enumerate() {
                if l == i {
                    let col = &mut self.work.diff[cols * d..(cols + 1) * d];
                    for ((c, &y), &m) in col.iter_mut().zip(&data[p * d..(p + 1) * d]).zip(mu) {
                        *c = y - m;
                    }
                    cols += 1;
                }
            }
            let centred = MatRef::from_column_major_slice(&self.work.diff[..cols * d], d, cols);
            let sigma = &mut self.sigma[i * d * d..(i + 1) * d * d];
            triangular_matmul(
                MatMut::from_column_major_slice_mut(sigma, d, d),
                BlockStructure::TriangularLower,
                Accum::Replace,
                centred,
                BlockStructure::Rectangular,
                centred.transpose(),
                BlockStructure::Rectangular,
                1.0 / k as f64,
                Par::Seq,
            );
            clear_upper_simd_state();
            mirror_lower(sigma, d);
            for j in 0..d {
                sigma[j * d + j] += INIT_REGULARIZATION;
            }
        }
        let uniform = (1.0 / k as f64).ln();
        self.logmass.iter_mut().for_each(|v| *v = uniform);
        Ok(())
    }

    /// Cholesky-factors every Σ_i = L_i L_iᵀ (adding jitter to Σ_i if it is not PD) and caches
    /// L_i⁻¹ and ½ log det Σ_i.
    fn factor_clusters(&mut self) -> Result<usize, DynamicsError> {
        let (d, k) = (self.d, self.k);
        let mut steps = 0;
        for i in 0..k {
            let r = i * d * d..(i + 1) * d * d;
            let w = &mut self.work;
            let taken = w
                .chol
                .factor_with_jitter(&mut self.sigma[r.clone()], &mut w.factor, d)
                .ok_or(DynamicsError::NotPositiveDefinite {
                    what: "GMM cluster covariance",
                    index: i,
                })?;
            steps += taken;
            self.half_logdet[i] = half_log_det(&w.factor, d);
            let inv = &mut self.chol_inv[r];
            inv.iter_mut().for_each(|v| *v = 0.0);
            invert_lower_triangular(
                MatMut::from_column_major_slice_mut(inv, d, d),
                MatRef::from_column_major_slice(&w.factor, d, d),
                Par::Seq,
            );
            clear_upper_simd_state();
        }
        Ok(steps)
    }

    /// Fills `work.logobs` with log π_i + log N(y_n; μ_i, Σ_i) for the EM data.
    fn estep(&mut self, data: &[f64], n: usize) {
        let w = &mut self.work;
        log_densities_into(
            ClusterFactors {
                d: self.d,
                k: self.k,
                mu: &self.mu,
                logmass: &self.logmass,
                chol_inv: &self.chol_inv,
                half_logdet: &self.half_logdet,
            },
            data,
            n,
            &mut w.diff,
            &mut w.white,
            &mut w.logobs,
        );
    }

    /// Row log-sums of `work.logobs` (log p(y_n) = log Σ_i p(y_n, i), into `work.row_lse`), their
    /// total (the log-likelihood), and, for the M-step, e_ni = exp(log p(y_n, i) − max_i) in
    /// `work.weights` and 1 / Σ_i e_ni in `work.row_sum`.
    fn row_log_sums(&mut self, n: usize) -> f64 {
        let k = self.k;
        let w = &mut self.work;
        w.row_max.iter_mut().for_each(|v| *v = f64::NEG_INFINITY);
        for i in 0..k {
            for (m, &l) in w.row_max.iter_mut().zip(&w.logobs[i * n..(i + 1) * n]) {
                *m = m.max(l);
            }
        }
        // The reference's logsum: a row whose max is −∞ is shifted by 0.
        for m in w.row_max.iter_mut() {
            if *m == f64::NEG_INFINITY {
                *m = 0.0;
            }
        }
        w.row_sum.iter_mut().for_each(|v| *v = 0.0);
        for i in 0..k {
            let cols = w.weights[i * n..(i + 1) * n]
                .iter_mut()
                .zip(&w.logobs[i * n..(i + 1) * n]);
            for ((e, &l), (s, &m)) in cols.zip(w.row_sum.iter_mut().zip(&w.row_max)) {
                *e = exp_flushed(l - m);
                *s += *e;
            }
        }
        let mut ll = 0.0;
        for ((lse, s), &m) in w
            .row_lse
            .iter_mut()
            .zip(w.row_sum.iter_mut())
            .zip(&w.row_max)
        {
            *lse = s.ln() + m;
            ll += *lse;
            *s = 1.0 / *s;
        }
        ll
    }

    /// M-step from `row_log_sums`' buffers.
    ///
    /// Responsibilities r_ni = e_ni / Σ_i e_ni; per cluster S_i = Σ_n r_ni, log π_i =
    /// log S_i − log Σ_i S_i, and weights r_ni / S_i: the reference's log-space quantities with
    /// one `exp` per entry. A cluster whose S_i is below 1e-250 (its responsibilities may have
    /// underflowed) is recomputed in log space, exactly as the reference does.
    fn mstep(&mut self, data: &[f64], n: usize, regularization: f64) {
        let (d, k) = (self.d, self.k);
        let w = &mut self.work;
        for i in 0..k {
            let col = &mut w.weights[i * n..(i + 1) * n];
            let mut total = 0.0;
            for (r, &inv) in col.iter_mut().zip(&w.row_sum) {
                *r *= inv;
                total += *r;
            }
            w.col[i] = if total >= 1e-250 {
                total.ln()
            } else {
                // log S_i = log Σ_n exp(log p(n, i) − log p(n)), shifted by its max.
                let logobs = &w.logobs[i * n..(i + 1) * n];
                log_sum_exp(logobs.iter().zip(&w.row_lse).map(|(&l, &r)| l - r))
            };
        }
        let total = log_sum_exp(w.col.iter().copied());
        let small = (1.0 / k as f64) * 1e-4;
        for i in 0..k {
            self.logmass[i] = w.col[i] - total;
            let weights = &mut w.weights[i * n..(i + 1) * n];
            if self.logmass[i].exp() < small {
                weights.iter_mut().for_each(|v| *v = 1.0 / n as f64);
            } else if w.col[i].exp() >= 1e-250 {
                // Weights below 1e-300 (relative to the cluster's total of 1) are flushed to
                // zero: they cannot move μ_i or Σ_i, and subnormal arithmetic is slow.
                let scale = 1.0 / w.col[i].exp();
                weights.iter_mut().for_each(|v| {
                    let x = *v * scale;
                    *v = if x < 1e-300 { 0.0 } else { x };
                });
            } else {
                let norm = w.col[i];
                let logobs = &w.logobs[i * n..(i + 1) * n];
                for ((v, &l), &r) in weights.iter_mut().zip(logobs).zip(&w.row_lse) {
                    *v = exp_flushed(l - r - norm);
                }
            }
        }
        // Means: μ (D × K, column-major = (K, D) row-major) = Y (D × N) · W (N × K).
        let y = MatRef::from_column_major_slice(data, d, n);
        matmul(
            MatMut::from_column_major_slice_mut(&mut self.mu, d, k),
            Accum::Replace,
            y,
            MatRef::from_column_major_slice(&w.weights, n, k),
            1.0,
            Par::Seq,
        );
        clear_upper_simd_state();
        // Covariances: Σ_i = Σ_n w_ni (y_n − μ_i)(y_n − μ_i)ᵀ + reg I, as B Bᵀ with the columns
        // of B = √w_ni (y_n − μ_i); each cluster on its own (the same numbers on any thread).
        let sigmas = self.sigma[..k * d * d].chunks_mut(d * d);
        let parts = sigmas.zip(self.mu.chunks(d)).zip(w.weights.chunks(n));
        if crate::parallel::worth_splitting(k, d * d * n) {
            use rayon::prelude::*;
            let parts: Vec<_> = parts.collect();
            crate::parallel::pool().install(|| {
                parts.into_par_iter().for_each_init(
                    || vec![0.0; d * n],
                    |diff, ((sigma, mu), weights)| {
                        weighted_covariance(data, mu, weights, regularization, diff, sigma)
                    },
                )
            });
        } else {
            for ((sigma, mu), weights) in parts {
                weighted_covariance(data, mu, weights, regularization, &mut w.diff, sigma);
            }
        }
    }

    /// The cached factors of a fitted model.
    pub(crate) fn factors(&self) -> ClusterFactors<'_> {
        ClusterFactors {
            d: self.d,
            k: self.k,
            mu: &self.mu,
            logmass: &self.logmass,
            chol_inv: &self.chol_inv,
            half_logdet: &self.half_logdet,
        }
    }

    /// log π_i + log N(y; μ_i, Σ_i) for every point y of `points` ((M, D) row-major) and
    /// cluster i, as an (M, K) row-major array.
    pub fn log_densities(&self, points: &[f64]) -> Result<Vec<f64>, DynamicsError> {
        if !self.is_fitted() {
            return Err(DynamicsError::PriorEmpty);
        }
        let d = self.d;
        if !points.len().is_multiple_of(d) {
            return Err(DynamicsError::Length {
                array: "points",
                layout: format!("(M, D) with D = {d}"),
                expected: (points.len() / d) * d,
                actual: points.len(),
            });
        }
        let m = points.len() / d;
        let mut diff = vec![0.0; d * m];
        let mut white = vec![0.0; d * m];
        let mut by_cluster = vec![0.0; m * self.k];
        log_densities_into(
            self.factors(),
            points,
            m,
            &mut diff,
            &mut white,
            &mut by_cluster,
        );
        let mut out = vec![0.0; m * self.k];
        for i in 0..self.k {
            for p in 0..m {
                out[p * self.k + i] = by_cluster[i * m + p];
            }
        }
        Ok(out)
    }
}

/// Σ = Σ_n w_n (y_n − μ)(y_n − μ)ᵀ + reg I into `sigma` (D × D), with D·N scratch in `diff`.
fn weighted_covariance(
    data: &[f64],
    mu: &[f64],
    weights: &[f64],
    regularization: f64,
    diff: &mut [f64],
    sigma: &mut [f64],
) {
    let d = mu.len();
    centre_weighted(data, mu, weights, diff);
    let b = MatRef::from_column_major_slice(&diff[..d * weights.len()], d, weights.len());
    triangular_matmul(
        MatMut::from_column_major_slice_mut(sigma, d, d),
        BlockStructure::TriangularLower,
        Accum::Replace,
        b,
        BlockStructure::Rectangular,
        b.transpose(),
        BlockStructure::Rectangular,
        1.0,
        Par::Seq,
    );
    clear_upper_simd_state();
    mirror_lower(sigma, d);
    for j in 0..d {
        sigma[j * d + j] += regularization;
    }
}

/// Borrowed view of a fitted mixture's parameters and cached factors.
#[derive(Clone, Copy)]
pub(crate) struct ClusterFactors<'a> {
    pub(crate) d: usize,
    pub(crate) k: usize,
    pub(crate) mu: &'a [f64],
    pub(crate) logmass: &'a [f64],
    pub(crate) chol_inv: &'a [f64],
    pub(crate) half_logdet: &'a [f64],
}

/// Writes log π_i − D/2 log 2π − ½ log det Σ_i − ½ ‖L_i⁻¹ (y_p − μ_i)‖² into `out[i·m + p]`
/// (M × K column-major) for the `m` points of `points` ((M, D) row-major). `diff` and `white`
/// hold at least D·M entries of scratch each.
pub(crate) fn log_densities_into(
    f: ClusterFactors<'_>,
    points: &[f64],
    m: usize,
    diff: &mut [f64],
    white: &mut [f64],
    out: &mut [f64],
) {
    let d = f.d;
    let out = &mut out[..f.k * m];
    if crate::parallel::worth_splitting(f.k, d * d * m) {
        // Each cluster's column on its own (scratch per task): the same numbers as below.
        use rayon::prelude::*;
        crate::parallel::pool().install(|| {
            out.par_chunks_mut(m).enumerate().for_each_init(
                || (vec![0.0; d * m], vec![0.0; d * m]),
                |(diff, white), (i, col)| cluster_log_density(f, i, points, diff, white, col),
            )
        });
        return;
    }
    for (i, col) in out.chunks_mut(m).enumerate() {
        cluster_log_density(f, i, points, &mut diff[..d * m], &mut white[..d * m], col);
    }
}

/// Cluster i's column of [`log_densities_into`]: log π_i + log N(y_p; μ_i, Σ_i) for every point
/// into `out` (M entries), with D·M entries of scratch in `diff` and `white`.
fn cluster_log_density(
    f: ClusterFactors<'_>,
    i: usize,
    points: &[f64],
    diff: &mut [f64],
    white: &mut [f64],
    out: &mut [f64],
) {
    let (d, m) = (f.d, out.len());
    let constant = -0.5 * d as f64 * (2.0 * std::f64::consts::PI).ln();
    let mu = &f.mu[i * d..(i + 1) * d];
    centre(points, mu, diff);
    let l_inv = MatRef::from_column_major_slice(&f.chol_inv[i * d * d..(i + 1) * d * d], d, d);
    matmul(
        MatMut::from_column_major_slice_mut(white, d, m),
        Accum::Replace,
        l_inv,
        MatRef::from_column_major_slice(diff, d, m),
        1.0,
        Par::Seq,
    );
    clear_upper_simd_state();
    let base = constant - f.half_logdet[i];
    log_density_from_white(white, d, base, f.logmass[i], out);
}
