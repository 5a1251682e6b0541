//! The GMM dynamics prior (the reference's `dynamics_prior_gmm.py` and `GMM.inference`).
//!
//! The prior keeps the condition's recent trajectories, fits a [`Gmm`] over all their transition
//! points y = [x_t; u_t; x_{t+1}], and turns it into a normal-inverse-Wishart prior
//! (μ0, Φ, m, n0) for the points of one time step: with w_i the mean responsibility of cluster i
//! over those points, μ0 = Σ_i w_i μ_i, Φ = Σ_i w_i (Σ_i + (μ_i − μ0)(μ_i − μ0)ᵀ), m = 1 and
//! n0 = (N_pts − 2 − D)/N_pts (N_pts the GMM's points), Φ, m and n0 all times the strength.

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

use super::error::DynamicsError;
use super::gmm::{EmReport, Gmm, GmmInit, GmmOptions, log_densities_into};
use super::input::{check_samples, transition_point};
use super::labels::SplitMix64;
use super::linalg::{clear_upper_simd_state, log_sum_exp};
use crate::codec::{CodecError, Reader, Writer, corrupt};
use crate::shape::Shape;

/// Settings of the GMM prior. The defaults are the values of docs/design.md §4 (and of the
/// reference cases).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PriorOptions {
    /// Upper bound on the number of clusters K, 20.
    pub max_clusters: usize,
    /// Points per cluster used to choose K = max(2, min(max_clusters, ⌊N_pts / this⌋)), 40.
    pub min_samples_per_cluster: usize,
    /// The reference's `max_samples`, 20. As in the reference, the prior keeps the last
    /// `max_samples − 1` trajectories (19 with the default): see
    /// [`PriorOptions::kept_trajectories`].
    pub max_samples: usize,
    /// Multiplier of Φ, m and n0 (and of the initial-state prior's), 1.
    pub strength: f64,
    /// EM settings.
    pub gmm: GmmOptions,
}

impl Default for PriorOptions {
    fn default() -> Self {
        Self {
            max_clusters: 20,
            min_samples_per_cluster: 40,
            max_samples: 20,
            strength: 1.0,
            gmm: GmmOptions::default(),
        }
    }
}

impl PriorOptions {
    /// How many trajectories the prior keeps: `max_samples − 1`, as the reference
    /// (`start = max(0, N − max_samples + 1)`).
    pub fn kept_trajectories(&self) -> usize {
        self.max_samples.saturating_sub(1)
    }

    /// K for `points` transition points: max(2, min(max_clusters, ⌊points / min_per_cluster⌋)),
    /// and never more than the points themselves (so that no cluster starts empty).
    pub fn clusters_for(&self, points: usize) -> usize {
        let by_size = points / self.min_samples_per_cluster.max(1);
        self.max_clusters.min(by_size).max(2).min(points).max(1)
    }

    fn validate(&self) -> Result<(), DynamicsError> {
        if self.max_samples < 2 {
            return Err(DynamicsError::InvalidOption {
                name: "max_samples",
                reason: "must be at least 2 (the prior keeps max_samples − 1 trajectories)",
            });
        }
        if self.max_clusters == 0 {
            return Err(DynamicsError::InvalidOption {
                name: "max_clusters",
                reason: "must be at least 1",
            });
        }
        if !(self.strength.is_finite() && self.strength > 0.0) {
            return Err(DynamicsError::InvalidOption {
                name: "strength",
                reason: "must be finite and positive",
            });
        }
        Ok(())
    }
}

/// A normal-inverse-Wishart prior of a Gaussian of D dimensions: of one time step's points, or
/// of the initial state ([`InitialStatePrior`]).
#[derive(Debug, Clone, PartialEq)]
pub struct NiwPrior {
    /// Prior mean μ0, (D).
    pub mu0: Vec<f64>,
    /// Prior scatter Φ, (D, D) row-major (already multiplied by m, as the reference does).
    pub phi: Vec<f64>,
    /// Prior weight of the mean, m.
    pub m: f64,
    /// Prior degrees of freedom, n0.
    pub n0: f64,
}

/// The priors of every time step t < T − 1 of one set of samples.
#[derive(Debug, Clone, PartialEq)]
pub struct StepPriors {
    /// D = 2 dX + dU.
    pub dim: usize,
    /// μ0 per step, (T − 1, D).
    pub mu0: Vec<f64>,
    /// Φ per step, (T − 1, D, D).
    pub phi: Vec<f64>,
    /// m per step, (T − 1).
    pub m: Vec<f64>,
    /// n0 per step, (T − 1).
    pub n0: Vec<f64>,
}

impl StepPriors {
    /// Number of steps (T − 1).
    pub fn steps(&self) -> usize {
        self.m.len()
    }
}

/// The prior of the initial state, a normal-inverse-Wishart prior of x_0 (D = dX): μ0 the mean
/// of x_0 over the kept trajectories, Φ = m · diag(var x_0) (diagonal), m = n0 = dX · strength
/// (the reference's `initial_state`).
pub type InitialStatePrior = NiwPrior;

/// The GMM prior of one condition: its recent trajectories and the mixture fitted to them.
pub struct GmmPrior {
    options: PriorOptions,
    rng: SplitMix64,
    shape: Option<Shape>,
    /// Kept trajectories, oldest first: (n_traj, T, dX) and (n_traj, T, dU).
    x: Vec<f64>,
    u: Vec<f64>,
    n_traj: usize,
    /// GMM data, (n_traj (T − 1), D): row s (T − 1) + t is [x_t, u_t, x_{t+1}] of trajectory s.
    points: Vec<f64>,
    gmm: Gmm,
    last_report: Option<EmReport>,
}

impl std::fmt::Debug for GmmPrior {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GmmPrior")
            .field("options", &self.options)
            .field("shape", &self.shape)
            .field("trajectories", &self.n_traj)
            .field("gmm", &self.gmm)
            .finish_non_exhaustive()
    }
}

impl GmmPrior {
    /// An empty prior; `seed` seeds the labels of every EM (re)initialisation.
    pub fn new(options: PriorOptions, seed: u64) -> Self {
        Self {
            options,
            rng: SplitMix64::new(seed),
            shape: None,
            x: Vec::new(),
            u: Vec::new(),
            n_traj: 0,
            points: Vec::new(),
            gmm: Gmm::new(),
            last_report: None,
        }
    }

    /// The options.
    pub fn options(&self) -> &PriorOptions {
        &self.options
    }

    /// The fitted mixture.
    pub fn gmm(&self) -> &Gmm {
        &self.gmm
    }

    /// Number of trajectories held.
    pub fn trajectories(&self) -> usize {
        self.n_traj
    }

    /// The report of the last EM run.
    pub fn last_report(&self) -> Option<&EmReport> {
        self.last_report.as_ref()
    }

    /// The prior between two updates into a state file ([`crate::codec`]): its generator, a
    /// byte saying whether it has seen samples, the kept trajectories and the mixture. The
    /// options are the config's and are not written; the transition points are rebuilt at every
    /// update; the last EM report is not kept.
    pub fn encode(&self, w: &mut Writer) {
        w.u64(self.rng.state());
        w.u8(u8::from(self.shape.is_some()));
        w.u64(self.n_traj as u64);
        w.vec(&self.x);
        w.vec(&self.u);
        self.gmm.encode(w);
    }

    /// A prior of a condition of `shape` under `options` from [`Self::encode`]'s bytes: its
    /// next update takes the same steps as the one written would have.
    pub fn decode(
        r: &mut Reader<'_>,
        options: PriorOptions,
        shape: Shape,
    ) -> Result<Self, CodecError> {
        let rng = SplitMix64::new(r.u64("prior generator")?);
        let seen = match r.u8("prior samples flag")? {
            0 => false,
            1 => true,
            f => return Err(corrupt("prior samples flag", &format!("byte {f}"))),
        };
        let n_traj = r.usize("prior trajectories")?;
        if n_traj > options.kept_trajectories() || (n_traj > 0) != seen {
            return Err(corrupt(
                "prior trajectories",
                &format!(
                    "{n_traj} kept (samples seen: {seen}); [dynamics] keeps at most {}",
                    options.kept_trajectories()
                ),
            ));
        }
        let x = r.finite_vec("prior states", n_traj * shape.t * shape.dx)?;
        let u = r.finite_vec("prior actions", n_traj * shape.t * shape.du)?;
        let gmm = Gmm::decode(r, shape.d())?;
        Ok(Self {
            options,
            rng,
            shape: seen.then_some(shape),
            x,
            u,
            n_traj,
            points: Vec::new(),
            gmm,
            last_report: None,
        })
    }

    /// Adds `n` trajectories `x` (n, T, dX) and `u` (n, T, dU), drops all but the last
    /// `max_samples − 1`, and refits the GMM (warm-started when K is unchanged; otherwise from
    /// labels drawn from the prior's seeded generator by `options.gmm.init`).
    pub fn update(
        &mut self,
        x: &[f64],
        u: &[f64],
        shape: Shape,
        n: usize,
    ) -> Result<EmReport, DynamicsError> {
        self.update_inner(x, u, shape, n, None)
    }

    /// As [`GmmPrior::update`], but a non-warm-started EM starts from the given labels (one per
    /// GMM point, row r = s (T − 1) + t over the kept trajectories): the reference's `gmm_cidx`.
    pub fn update_with_labels(
        &mut self,
        x: &[f64],
        u: &[f64],
        shape: Shape,
        n: usize,
        labels: &[usize],
    ) -> Result<EmReport, DynamicsError> {
        self.update_inner(x, u, shape, n, Some(labels))
    }

    fn update_inner(
        &mut self,
        x: &[f64],
        u: &[f64],
        shape: Shape,
        n: usize,
        labels: Option<&[usize]>,
    ) -> Result<EmReport, DynamicsError> {
        self.options.validate()?;
        check_samples(x, u, shape, n)?;
        if n == 0 {
            return Err(DynamicsError::TooFewSamples { n, min: 1 });
        }
        if let Some(expected) = self.shape
            && expected != shape
        {
            return Err(DynamicsError::ShapeMismatch {
                expected,
                got: shape,
            });
        }
        self.shape = Some(shape);
        self.x.extend_from_slice(x);
        self.u.extend_from_slice(u);
        self.n_traj += n;
        let keep = self.options.kept_trajectories();
        if self.n_traj > keep {
            let drop = self.n_traj - keep;
            self.x.drain(..drop * shape.t * shape.dx);
            self.u.drain(..drop * shape.t * shape.du);
            self.n_traj = keep;
        }

        let (d, steps) = (shape.d(), shape.t - 1);
        let n_points = self.n_traj * steps;
        self.points.resize(n_points * d, 0.0);
        for s in 0..self.n_traj {
            for t in 0..steps {
                let r = s * steps + t;
                transition_point(
                    &self.x,
                    &self.u,
                    shape,
                    s,
                    t,
                    &mut self.points[r * d..(r + 1) * d],
                );
            }
        }
        let k = self.options.clusters_for(n_points);
        let init = match labels {
            Some(l) => GmmInit::Labels(l),
            None => GmmInit::Random(&mut self.rng),
        };
        // On an EM error the mixture is left unfitted (eval reports PriorEmpty) and the next
        // update starts afresh; the trajectories stay.
        self.last_report = None;
        let report = self.gmm.fit(&self.points, d, k, init, &self.options.gmm)?;
        self.last_report = Some(report);
        Ok(report)
    }

    /// (m, n0) of the step priors: m = strength, n0 = strength · (N_pts − 2 − D)/N_pts.
    ///
    /// N_pts is the number of points of the last EM. (The reference uses the point count of the
    /// last *re-initialisation*, which is stale after warm starts on a grown data set; the two
    /// agree on a single update, as in the reference cases.)
    fn m_n0(&self) -> (f64, f64) {
        let np = self.gmm.points() as f64;
        let d = self.gmm.dim() as f64;
        let s = self.options.strength;
        (s, s * (np - 2.0 - d) / np)
    }

    /// The prior for one set of query points, (M, D) row-major (the reference's `eval`).
    pub fn eval(&self, points: &[f64]) -> Result<NiwPrior, DynamicsError> {
        if !self.gmm.is_fitted() {
            return Err(DynamicsError::PriorEmpty);
        }
        let (d, k) = (self.gmm.dim(), self.gmm.clusters());
        if points.is_empty() || !points.len().is_multiple_of(d) {
            return Err(DynamicsError::Length {
                array: "points",
                layout: format!("(M, D) with D = {d} and M ≥ 1"),
                expected: d * (points.len() / d).max(1),
                actual: points.len(),
            });
        }
        if let Some(pos) = points.iter().position(|v| !v.is_finite()) {
            return Err(DynamicsError::NonFinite {
                array: "points",
                sample: pos / d,
                t: 0,
                entry: pos % d,
                value: points[pos],
            });
        }
        let m_pts = points.len() / d;
        let mut diff = vec![0.0; d * m_pts];
        let mut white = vec![0.0; d * m_pts];
        let mut logobs = vec![0.0; m_pts * k];
        log_densities_into(
            self.gmm.factors(),
            points,
            m_pts,
            &mut diff,
            &mut white,
            &mut logobs,
        );
        let mut logw = vec![0.0; k];
        mean_log_responsibilities(&mut logobs, m_pts, k, 0..m_pts, &mut logw);
        let mut mu0 = vec![0.0; d];
        let mut phi = vec![0.0; d * d];
        let sigma = self.gmm.sigma();
        for (i, &lw) in logw.iter().enumerate() {
            let w = lw.exp();
            for (p, &s) in phi.iter_mut().zip(&sigma[i * d * d..(i + 1) * d * d]) {
                *p += w * s;
            }
        }
        let mut spread = vec![0.0; d * k];
        self.finish_moments(&logw, &mut mu0, &mut phi, &mut spread);
        let (m, n0) = self.m_n0();
        Ok(NiwPrior { mu0, phi, m, n0 })
    }

    /// The priors of every step t < T − 1 for the samples `x` (n, T, dX), `u` (n, T, dU): the
    /// query points of step t are the n transitions [x_t; u_t; x_{t+1}]. One density evaluation
    /// over all n (T − 1) points, one product for Σ_i w_i Σ_i over all steps.
    pub fn eval_steps(
        &self,
        x: &[f64],
        u: &[f64],
        shape: Shape,
        n: usize,
    ) -> Result<StepPriors, DynamicsError> {
        check_samples(x, u, shape, n)?;
        if n == 0 {
            return Err(DynamicsError::TooFewSamples { n, min: 1 });
        }
        if !self.gmm.is_fitted() {
            return Err(DynamicsError::PriorEmpty);
        }
        let (d, k, steps) = (shape.d(), self.gmm.clusters(), shape.t - 1);
        // The horizon may differ; the transition space may not.
        if let Some(expected) = self.shape
            && ((expected.dx, expected.du) != (shape.dx, shape.du) || d != self.gmm.dim())
        {
            return Err(DynamicsError::ShapeMismatch {
                expected,
                got: shape,
            });
        }
        // Points grouped by step: column t·n + s is sample s at step t.
        let m_pts = steps * n;
        let mut points = vec![0.0; m_pts * d];
        for t in 0..steps {
            for s in 0..n {
                let r = t * n + s;
                transition_point(x, u, shape, s, t, &mut points[r * d..(r + 1) * d]);
            }
        }
        let mut diff = vec![0.0; d * m_pts];
        let mut white = vec![0.0; d * m_pts];
        let mut logobs = vec![0.0; m_pts * k];
        log_densities_into(
            self.gmm.factors(),
            &points,
            m_pts,
            &mut diff,
            &mut white,
            &mut logobs,
        );
        drop((diff, white));
        // log w per step, (T − 1, K) row-major = K × (T − 1) column-major.
        let mut logw = vec![0.0; steps * k];
        for t in 0..steps {
            mean_log_responsibilities(
                &mut logobs,
                m_pts,
                k,
                t * n..(t + 1) * n,
                &mut logw[t * k..(t + 1) * k],
            );
        }
        let w: Vec<f64> = logw.iter().map(|v| v.exp()).collect();
        // Σ_i w_ti Σ_i for all t: (D², T − 1) col-major = Σ (D² × K) · Wᵀ (K × (T − 1)).
        let mut phi = vec![0.0; steps * d * d];
        matmul(
            MatMut::from_column_major_slice_mut(&mut phi, d * d, steps),
            Accum::Replace,
            MatRef::from_column_major_slice(self.gmm.sigma(), d * d, k),
            MatRef::from_column_major_slice(&w, k, steps),
            1.0,
            Par::Seq,
        );
        clear_upper_simd_state();
        let mut mu0 = vec![0.0; steps * d];
        let mut spread = vec![0.0; d * k];
        for t in 0..steps {
            self.finish_moments(
                &logw[t * k..(t + 1) * k],
                &mut mu0[t * d..(t + 1) * d],
                &mut phi[t * d * d..(t + 1) * d * d],
                &mut spread,
            );
        }
        let (m, n0) = self.m_n0();
        Ok(StepPriors {
            dim: d,
            mu0,
            phi,
            m: vec![m; steps],
            n0: vec![n0; steps],
        })
    }

    /// Given log w and Φ = Σ_i w_i Σ_i: writes μ0 = Σ_i w_i μ_i, adds
    /// Σ_i w_i (μ_i − μ0)(μ_i − μ0)ᵀ to Φ, symmetrises it and multiplies it by m = strength.
    fn finish_moments(&self, logw: &[f64], mu0: &mut [f64], phi: &mut [f64], spread: &mut [f64]) {
        let (d, k) = (self.gmm.dim(), self.gmm.clusters());
        let mu = self.gmm.mu();
        mu0.iter_mut().for_each(|v| *v = 0.0);
        for (i, &lw) in logw.iter().enumerate() {
            let w = lw.exp();
            for (m0, &mv) in mu0.iter_mut().zip(&mu[i * d..(i + 1) * d]) {
                *m0 += w * mv;
            }
        }
        // Columns √w_i (μ_i − μ0) of a D × K matrix C; Φ += C Cᵀ.
        for (i, &lw) in logw.iter().enumerate() {
            let s = lw.exp().sqrt();
            for ((c, &mv), &m0) in spread[i * d..(i + 1) * d]
                .iter_mut()
                .zip(&mu[i * d..(i + 1) * d])
                .zip(mu0.iter())
            {
                *c = s * (mv - m0);
            }
        }
        let c = MatRef::from_column_major_slice(&spread[..d * k], d, k);
        matmul(
            MatMut::from_column_major_slice_mut(phi, d, d),
            Accum::Add,
            c,
            c.transpose(),
            1.0,
            Par::Seq,
        );
        clear_upper_simd_state();
        let strength = self.options.strength;
        for a in 0..d {
            for b in a..d {
                let v = 0.5 * (phi[a * d + b] + phi[b * d + a]) * strength;
                phi[a * d + b] = v;
                phi[b * d + a] = v;
            }
        }
    }

    /// The prior of the initial state from the kept trajectories.
    pub fn initial_state(&self) -> Result<InitialStatePrior, DynamicsError> {
        let Some(shape) = self.shape else {
            return Err(DynamicsError::PriorEmpty);
        };
        if self.n_traj == 0 {
            return Err(DynamicsError::PriorEmpty);
        }
        let (dx, tt, nt) = (shape.dx, shape.t, self.n_traj);
        let (mu0, var) = mean_var_x0(&self.x, nt, tt, dx);
        let m = dx as f64 * self.options.strength;
        let mut phi = vec![0.0; dx * dx];
        for j in 0..dx {
            phi[j * dx + j] = var[j] * m;
        }
        Ok(InitialStatePrior { mu0, phi, m, n0: m })
    }
}

/// Mean and population variance (numpy's default, ddof = 0) of x_0 over `n` trajectories of
/// `x` (n, T, dX).
pub(crate) fn mean_var_x0(x: &[f64], n: usize, t: usize, dx: usize) -> (Vec<f64>, Vec<f64>) {
    let mut mean = vec![0.0; dx];
    for s in 0..n {
        for (m, &v) in mean.iter_mut().zip(&x[s * t * dx..s * t * dx + dx]) {
            *m += v;
        }
    }
    mean.iter_mut().for_each(|m| *m /= n as f64);
    let mut var = vec![0.0; dx];
    for s in 0..n {
        for ((v, &xv), &m) in var
            .iter_mut()
            .zip(&x[s * t * dx..s * t * dx + dx])
            .zip(&mean)
        {
            *v += (xv - m) * (xv - m);
        }
    }
    var.iter_mut().for_each(|v| *v /= n as f64);
    (mean, var)
}

/// For the query points `rows` of `logobs` (M × K column-major log-densities): normalises each
/// point's row to log responsibilities and writes log of their mean per cluster into `logw`
/// (the reference's `clusterwts`). Modifies those rows of `logobs`.
fn mean_log_responsibilities(
    logobs: &mut [f64],
    m: usize,
    k: usize,
    rows: std::ops::Range<usize>,
    logw: &mut [f64],
) {
    let count = rows.len() as f64;
    for p in rows.clone() {
        let lse = log_sum_exp((0..k).map(|i| logobs[i * m + p]));
        for i in 0..k {
            logobs[i * m + p] -= lse;
        }
    }
    for (i, lw) in logw.iter_mut().enumerate() {
        let col = &logobs[i * m + rows.start..i * m + rows.end];
        *lw = log_sum_exp(col.iter().copied()) - count.ln();
    }
}
