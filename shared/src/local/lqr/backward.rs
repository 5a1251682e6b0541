//! The LQR backward pass (dynamic programming from t = T-1 down to 0), with the KL penalty
//! against a reference controller and the η increase on a non-positive-definite Q_uu.
//!
//! At each step the cost is augmented with the KL term of a reference controller
//! {K̄, k̄, C̄} (the previous controller; for MDGPS the global policy's linearisation),
//! C̃_t = C_t / (η + m) + η / (η + m) PKL_t, c̃_t likewise, with
//! PKL_t = [[K̄ᵀ C̄⁻¹ K̄, −K̄ᵀ C̄⁻¹], [−C̄⁻¹ K̄, C̄⁻¹]] and PKLv_t = [K̄ᵀ C̄⁻¹ k̄; −C̄⁻¹ k̄]
//! (m = `max_ent_traj`, 0 by default: then this is (C + η PKL)/η). Then
//! Q_t = C̃_t + Fᵀ V' F, q_t = c̃_t + Fᵀ (v' + V' f), symmetrised; Q_uu = L Lᵀ (Cholesky);
//! K = −Q_uu⁻¹ Q_ux, k = −Q_uu⁻¹ q_u, C = Q_uu⁻¹ (the maximum-entropy covariance);
//! V = Q_xx + Q_xu K, v = q_x + Q_xu k, V symmetrised.
//!
//! If a Cholesky factorisation fails at some t, the whole pass restarts at η = η0 + δ with
//! δ = del0, 2 del0, 4 del0, … (the reference code's rule); once η ≥ 1e16 it is an error naming t.

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::{cholesky_in_place, cholesky_in_place_scratch};
use faer::linalg::matmul::matmul;
use faer::linalg::triangular_solve::{
    solve_lower_triangular_in_place, solve_upper_triangular_in_place,
};
use faer::reborrow::{Reborrow, ReborrowMut};
use faer::{Accum, MatMut, MatRef, Par};

use crate::local::controller::LinearGaussianController;
use crate::local::lqr::LqrOptions;
use crate::local::lqr::error::LqrError;
use crate::local::lqr::view::{
    ControllerMut, ControllerRef, ControllerRole, CostRef, DynamicsRef, all_finite, positive,
    same_shape,
};
use crate::shape::Shape;

/// What one successful backward pass reports besides the controller.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BackwardInfo {
    /// The η actually used: the η given, or larger after non-PD retries.
    pub eta: f64,
    /// Number of sweeps from T-1 to 0 (1 + the number of retries).
    pub sweeps: usize,
}

/// A controller from one backward pass and the η it was computed at.
#[derive(Debug, Clone, PartialEq)]
pub struct Backward {
    /// The new controller {K, k, C}.
    pub controller: LinearGaussianController,
    /// The η actually used, and the number of sweeps.
    pub info: BackwardInfo,
}

/// Why one sweep stopped.
enum SweepFailure {
    /// Cholesky of Q_uu (or of Q_uu⁻¹) failed at this t.
    NotPositiveDefinite(usize),
    /// Finite inputs gave a non-finite value function at this t.
    Overflow(&'static str, usize),
}

/// Preallocated buffers for backward passes of one shape; reuse it across passes (the dual
/// search does) to allocate nothing per pass.
pub struct BackwardWorkspace {
    shape: Shape,
    /// PKL_t of the reference controller, (T, n, n), and PKLv_t, (T, n).
    pkl_m: Vec<f64>,
    pkl_v: Vec<f64>,
    /// Whether `pkl_m`, `pkl_v` hold a reference's terms (false: unconstrained pass).
    has_reference: bool,
    /// Q_t (n, n) and q_t (n).
    qtt: Vec<f64>,
    qt: Vec<f64>,
    /// V and v of the step after the current one, overwritten by the current step's.
    vxx: Vec<f64>,
    vx: Vec<f64>,
    /// V' F (dX, n) and v' + V' f (dX).
    vf: Vec<f64>,
    vnext: Vec<f64>,
    /// Cholesky factors (lower) of Q_uu and of C, (dU, dU).
    chol_q: Vec<f64>,
    chol_c: Vec<f64>,
    /// K̄ᵀ C̄⁻¹ (dX, dU) while building PKL.
    kt_p: Vec<f64>,
    /// Scratch memory of faer's Cholesky.
    stack: MemBuffer,
}

impl std::fmt::Debug for BackwardWorkspace {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BackwardWorkspace")
            .field("shape", &self.shape)
            .field("has_reference", &self.has_reference)
            .finish_non_exhaustive()
    }
}

impl BackwardWorkspace {
    /// Buffers for passes of shape `shape`.
    pub fn new(shape: Shape) -> Self {
        let Shape { t, dx, du } = shape;
        let n = shape.n();
        Self {
            shape,
            pkl_m: vec![0.0; t * n * n],
            pkl_v: vec![0.0; t * n],
            has_reference: false,
            qtt: vec![0.0; n * n],
            qt: vec![0.0; n],
            vxx: vec![0.0; dx * dx],
            vx: vec![0.0; dx],
            vf: vec![0.0; dx * n],
            vnext: vec![0.0; dx],
            chol_q: vec![0.0; du * du],
            chol_c: vec![0.0; du * du],
            kt_p: vec![0.0; dx * du],
            stack: MemBuffer::new(cholesky_in_place_scratch::<f64>(
                du,
                Par::Seq,
                Default::default(),
            )),
        }
    }

    /// The shape these buffers are for.
    pub fn shape(&self) -> Shape {
        self.shape
    }

    /// One KL-penalised backward pass at η = `eta` against `reference`, written into `out`.
    ///
    /// Checks shapes and finiteness of every input first. Returns the η actually used (larger
    /// than `eta` after non-PD retries) and the number of sweeps.
    pub fn run(
        &mut self,
        dynamics: DynamicsRef<'_>,
        cost: CostRef<'_>,
        reference: ControllerRef<'_>,
        eta: f64,
        options: &LqrOptions,
        mut out: ControllerMut<'_>,
    ) -> Result<BackwardInfo, LqrError> {
        self.check_inputs(&dynamics, &cost, &out)?;
        same_shape("reference controller", self.shape, reference.shape)?;
        reference.validate(ControllerRole::Reference)?;
        options.validate()?;
        positive("eta", eta)?;
        self.set_reference(reference);
        self.run_prepared(dynamics, cost, eta, options, &mut out)
    }

    /// One unconstrained backward pass (the cost alone, no KL term, no η), written into `out`.
    ///
    /// C = Q_uu⁻¹ is the maximum-entropy covariance of the cost. Errors if Q_uu is not positive
    /// definite at some t.
    pub fn run_unconstrained(
        &mut self,
        dynamics: DynamicsRef<'_>,
        cost: CostRef<'_>,
        mut out: ControllerMut<'_>,
    ) -> Result<(), LqrError> {
        self.check_inputs(&dynamics, &cost, &out)?;
        self.has_reference = false;
        match self.sweep(&dynamics, &cost, 1.0, 0.0, &mut out) {
            Ok(()) => Ok(()),
            Err(SweepFailure::NotPositiveDefinite(t)) => {
                Err(LqrError::CostNotPositiveDefinite { t })
            }
            Err(SweepFailure::Overflow(quantity, t)) => {
                Err(LqrError::NonFiniteResult { quantity, t })
            }
        }
    }

    fn check_inputs(
        &self,
        dynamics: &DynamicsRef<'_>,
        cost: &CostRef<'_>,
        out: &ControllerMut<'_>,
    ) -> Result<(), LqrError> {
        same_shape("dynamics", self.shape, dynamics.shape)?;
        same_shape("cost", self.shape, cost.shape)?;
        same_shape("output controller", self.shape, out.shape)?;
        dynamics.validate()?;
        cost.validate()?;
        out.check_lengths()
    }

    /// Builds PKL_t, PKLv_t of `reference` (inputs already checked).
    pub(crate) fn set_reference(&mut self, reference: ControllerRef<'_>) {
        let Shape { t: horizon, dx, du } = self.shape;
        let n = self.shape.n();
        for t in 0..horizon {
            let gain = mat(&reference.gain[t * du * dx..(t + 1) * du * dx], du, dx);
            let bias = mat(&reference.bias[t * du..(t + 1) * du], du, 1);
            let prec = mat(&reference.inv_covar[t * du * du..(t + 1) * du * du], du, du);
            let pkl = &mut self.pkl_m[t * n * n..(t + 1) * n * n];
            let pklv = &mut self.pkl_v[t * n..(t + 1) * n];
            // K̄ᵀ C̄⁻¹ (dX, dU).
            let mut kt_p = mat_mut(&mut self.kt_p, dx, du);
            matmul(
                kt_p.rb_mut(),
                Accum::Replace,
                gain.transpose(),
                prec,
                1.0,
                Par::Seq,
            );
            let mut m = mat_mut(pkl, n, n);
            // [[K̄ᵀ C̄⁻¹ K̄, −K̄ᵀ C̄⁻¹], [−C̄⁻¹ K̄, C̄⁻¹]].
            matmul(
                m.rb_mut().submatrix_mut(0, 0, dx, dx),
                Accum::Replace,
                kt_p.rb(),
                gain,
                1.0,
                Par::Seq,
            );
            copy_negated(m.rb_mut().submatrix_mut(0, dx, dx, du), kt_p.rb());
            matmul(
                m.rb_mut().submatrix_mut(dx, 0, du, dx),
                Accum::Replace,
                prec,
                gain,
                -1.0,
                Par::Seq,
            );
            m.rb_mut().submatrix_mut(dx, dx, du, du).copy_from(prec);
            // [K̄ᵀ C̄⁻¹ k̄; −C̄⁻¹ k̄].
            let mut v = mat_mut(pklv, n, 1);
            matmul(
                v.rb_mut().submatrix_mut(0, 0, dx, 1),
                Accum::Replace,
                kt_p.rb(),
                bias,
                1.0,
                Par::Seq,
            );
            matmul(
                v.rb_mut().submatrix_mut(dx, 0, du, 1),
                Accum::Replace,
                prec,
                bias,
                -1.0,
                Par::Seq,
            );
        }
        self.has_reference = true;
    }

    /// The retry loop over sweeps (inputs checked, reference set).
    pub(crate) fn run_prepared(
        &mut self,
        dynamics: DynamicsRef<'_>,
        cost: CostRef<'_>,
        eta0: f64,
        options: &LqrOptions,
        out: &mut ControllerMut<'_>,
    ) -> Result<BackwardInfo, LqrError> {
        let mut eta = eta0;
        let mut del = options.del0;
        let mut sweeps = 0;
        loop {
            sweeps += 1;
            match self.sweep(&dynamics, &cost, eta, options.max_ent_traj, out) {
                Ok(()) => return Ok(BackwardInfo { eta, sweeps }),
                Err(SweepFailure::NotPositiveDefinite(t)) => {
                    // The reference's rule: η = η0 + δ, δ doubling, error once η ≥ threshold.
                    eta = eta0 + del;
                    del *= 2.0;
                    if eta >= options.eta_error_threshold {
                        return Err(LqrError::NotPositiveDefinite {
                            t,
                            eta,
                            threshold: options.eta_error_threshold,
                        });
                    }
                }
                Err(SweepFailure::Overflow(quantity, t)) => {
                    return Err(LqrError::NonFiniteResult { quantity, t });
                }
            }
        }
    }

    /// One sweep from T-1 down to 0 at η (`has_reference` false: the cost alone).
    fn sweep(
        &mut self,
        dynamics: &DynamicsRef<'_>,
        cost: &CostRef<'_>,
        eta: f64,
        max_ent_traj: f64,
        out: &mut ControllerMut<'_>,
    ) -> Result<(), SweepFailure> {
        let horizon = self.shape.t;
        let n = self.shape.n();
        // C / (η + m) + η / (η + m) PKL; a multiplication by 1 / (η + m) instead of the
        // reference's division (≤ 1 ulp apart, and it vectorises).
        let scale = 1.0 / (eta + max_ent_traj);
        let weight = eta * scale;

        for t in (0..horizon).rev() {
            self.augment_cost(cost, t, scale, weight);
            if t + 1 < horizon {
                self.add_next_value(dynamics, t);
            }
            symmetrise(&mut self.qtt, n);
            self.solve_gains(t, out)?;
            self.set_covariance(t, out)?;
            self.update_value(t, out)?;
        }
        Ok(())
    }

    /// Q_t, q_t ← the cost at t, scaled and plus `weight` times PKL_t, PKLv_t when there is a
    /// reference; the cost alone otherwise.
    fn augment_cost(&mut self, cost: &CostRef<'_>, t: usize, scale: f64, weight: f64) {
        let n = self.shape.n();
        let cm = &cost.cm[t * n * n..(t + 1) * n * n];
        let cv = &cost.cv[t * n..(t + 1) * n];
        if self.has_reference {
            let pkl = &self.pkl_m[t * n * n..(t + 1) * n * n];
            let pklv = &self.pkl_v[t * n..(t + 1) * n];
            for ((q, &c), &p) in self.qtt.iter_mut().zip(cm).zip(pkl) {
                *q = c * scale + weight * p;
            }
            for ((q, &c), &p) in self.qt.iter_mut().zip(cv).zip(pklv) {
                *q = c * scale + weight * p;
            }
        } else {
            self.qtt.copy_from_slice(cm);
            self.qt.copy_from_slice(cv);
        }
    }

    /// Q_t += Fᵀ V' F and q_t += Fᵀ (v' + V' f): the value of the next step through the
    /// dynamics at t.
    fn add_next_value(&mut self, dynamics: &DynamicsRef<'_>, t: usize) {
        let Shape { dx, .. } = self.shape;
        let n = self.shape.n();
        let fm = mat(&dynamics.fm[t * dx * n..(t + 1) * dx * n], dx, n);
        let fv = mat(&dynamics.fv[t * dx..(t + 1) * dx], dx, 1);
        let vxx = mat(&self.vxx, dx, dx);
        let mut vf = mat_mut(&mut self.vf, dx, n);
        matmul(vf.rb_mut(), Accum::Replace, vxx, fm, 1.0, Par::Seq);
        matmul(
            mat_mut(&mut self.qtt, n, n),
            Accum::Add,
            fm.transpose(),
            vf.rb(),
            1.0,
            Par::Seq,
        );
        self.vnext.copy_from_slice(&self.vx);
        let mut vnext = mat_mut(&mut self.vnext, dx, 1);
        matmul(vnext.rb_mut(), Accum::Add, vxx, fv, 1.0, Par::Seq);
        matmul(
            mat_mut(&mut self.qt, n, 1),
            Accum::Add,
            fm.transpose(),
            vnext.rb(),
            1.0,
            Par::Seq,
        );
    }

    /// Q_uu = L Lᵀ into `chol_q`, then K = −Q_uu⁻¹ Q_ux and k = −Q_uu⁻¹ q_u into `out` at t.
    fn solve_gains(&mut self, t: usize, out: &mut ControllerMut<'_>) -> Result<(), SweepFailure> {
        let Shape { dx, du, .. } = self.shape;
        let n = self.shape.n();
        let qtt = mat(&self.qtt, n, n);
        let qt = mat(&self.qt, n, 1);
        copy_block(&mut self.chol_q, &self.qtt, n, (dx, dx), (du, du));
        let mut chol_q = mat_mut(&mut self.chol_q, du, du);
        factor(chol_q.rb_mut(), &mut self.stack, t)?;
        let l = chol_q.rb();
        let mut gain = mat_mut(&mut out.gain[t * du * dx..(t + 1) * du * dx], du, dx);
        copy_negated(gain.rb_mut(), qtt.submatrix(dx, 0, du, dx));
        solve_lower_triangular_in_place(l, gain.rb_mut(), Par::Seq);
        solve_upper_triangular_in_place(l.transpose(), gain.rb_mut(), Par::Seq);
        let mut bias = mat_mut(&mut out.bias[t * du..(t + 1) * du], du, 1);
        copy_negated(bias.rb_mut(), qt.submatrix(dx, 0, du, 1));
        solve_lower_triangular_in_place(l, bias.rb_mut(), Par::Seq);
        solve_upper_triangular_in_place(l.transpose(), bias.rb_mut(), Par::Seq);
        Ok(())
    }

    /// C = Q_uu⁻¹ from the factor in `chol_q`, its upper Cholesky factor, and C⁻¹ = Q_uu, into
    /// `out` at t.
    fn set_covariance(
        &mut self,
        t: usize,
        out: &mut ControllerMut<'_>,
    ) -> Result<(), SweepFailure> {
        let Shape { dx, du, .. } = self.shape;
        let n = self.shape.n();
        let l = mat(&self.chol_q, du, du);
        let range = t * du * du..(t + 1) * du * du;
        let covar_slice = &mut out.covar[range.clone()];
        {
            let mut covar = mat_mut(covar_slice, du, du);
            covar.fill(0.0);
            for i in 0..du {
                covar[(i, i)] = 1.0;
            }
            solve_lower_triangular_in_place(l, covar.rb_mut(), Par::Seq);
            solve_upper_triangular_in_place(l.transpose(), covar.rb_mut(), Par::Seq);
        }
        symmetrise(covar_slice, du);
        self.chol_c.copy_from_slice(covar_slice);
        let mut chol_c = mat_mut(&mut self.chol_c, du, du);
        factor(chol_c.rb_mut(), &mut self.stack, t)?;
        let mut upper = mat_mut(&mut out.chol_covar[range.clone()], du, du);
        for i in 0..du {
            for j in 0..du {
                upper[(i, j)] = if j >= i { chol_c[(j, i)] } else { 0.0 };
            }
        }
        copy_block(&mut out.inv_covar[range], &self.qtt, n, (dx, dx), (du, du));
        Ok(())
    }

    /// V = Q_xx + Q_xu K and v = q_x + Q_xu k from the gains in `out` at t, V symmetrised;
    /// an error if they or the controller at t are not finite.
    fn update_value(&mut self, t: usize, out: &ControllerMut<'_>) -> Result<(), SweepFailure> {
        let Shape { dx, du, .. } = self.shape;
        let n = self.shape.n();
        let qtt = mat(&self.qtt, n, n);
        let gain = mat(&out.gain[t * du * dx..(t + 1) * du * dx], du, dx);
        let bias = mat(&out.bias[t * du..(t + 1) * du], du, 1);
        let q_xu = qtt.submatrix(0, dx, dx, du);
        copy_block(&mut self.vxx, &self.qtt, n, (0, 0), (dx, dx));
        let mut vxx = mat_mut(&mut self.vxx, dx, dx);
        matmul(vxx.rb_mut(), Accum::Add, q_xu, gain, 1.0, Par::Seq);
        self.vx.copy_from_slice(&self.qt[..dx]);
        let mut vx = mat_mut(&mut self.vx, dx, 1);
        matmul(vx.rb_mut(), Accum::Add, q_xu, bias, 1.0, Par::Seq);
        symmetrise(&mut self.vxx, dx);
        if !all_finite(&self.vxx) || !all_finite(&self.vx) {
            return Err(SweepFailure::Overflow("value function V, v", t));
        }
        if !all_finite(&out.gain[t * du * dx..(t + 1) * du * dx])
            || !all_finite(&out.bias[t * du..(t + 1) * du])
            || !all_finite(&out.covar[t * du * du..(t + 1) * du * du])
            || !all_finite(&out.chol_covar[t * du * du..(t + 1) * du * du])
        {
            return Err(SweepFailure::Overflow("controller K, k, C", t));
        }
        Ok(())
    }
}

/// One KL-penalised backward pass at η = `eta` against `reference` (the previous controller, or
/// a global policy's linearisation): the new controller and the η actually used.
///
/// ```
/// use smtgps_shared::local::controller::LinearGaussianController;
/// use smtgps_shared::cost::expansion::CostExpansion;
/// use smtgps_shared::model::dynamics::LinearGaussianDynamics;
/// use smtgps_shared::local::lqr::{backward, LqrOptions};
/// use smtgps_shared::shape::Shape;
///
/// let shape = Shape::new(3, 1, 1);
/// let mut dynamics = LinearGaussianDynamics::zeros(shape);
/// dynamics.fm = vec![1.0, 1.0, 1.0, 1.0, 0.0, 0.0]; // x' = x + u
/// dynamics.x0sigma = vec![1.0];
/// let mut cost = CostExpansion::zeros(shape);
/// cost.cm = vec![1.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0];
/// let previous = LinearGaussianController::zero(shape, 1.0);
/// let result = backward(&dynamics, &cost, &previous, 1.0, &LqrOptions::default()).unwrap();
/// assert_eq!(result.info.eta, 1.0);
/// assert!(result.controller.gain[0] < 0.0);
/// ```
pub fn backward<'a>(
    dynamics: impl Into<DynamicsRef<'a>>,
    cost: impl Into<CostRef<'a>>,
    reference: impl Into<ControllerRef<'a>>,
    eta: f64,
    options: &LqrOptions,
) -> Result<Backward, LqrError> {
    let dynamics = dynamics.into();
    let mut controller = LinearGaussianController::zero(dynamics.shape, 1.0);
    let mut workspace = BackwardWorkspace::new(dynamics.shape);
    let info = workspace.run(
        dynamics,
        cost.into(),
        reference.into(),
        eta,
        options,
        (&mut controller).into(),
    )?;
    Ok(Backward { controller, info })
}

/// One unconstrained backward pass (cost alone, no KL term): the time-varying LQR controller,
/// with C = Q_uu⁻¹.
pub fn backward_unconstrained<'a>(
    dynamics: impl Into<DynamicsRef<'a>>,
    cost: impl Into<CostRef<'a>>,
) -> Result<LinearGaussianController, LqrError> {
    let dynamics = dynamics.into();
    let mut controller = LinearGaussianController::zero(dynamics.shape, 1.0);
    BackwardWorkspace::new(dynamics.shape).run_unconstrained(
        dynamics,
        cost.into(),
        (&mut controller).into(),
    )?;
    Ok(controller)
}

/// A row-major (rows, cols) view of `data`.
pub(crate) fn mat(data: &[f64], rows: usize, cols: usize) -> MatRef<'_, f64> {
    MatRef::from_row_major_slice(data, rows, cols)
}

/// A mutable row-major (rows, cols) view of `data`.
pub(crate) fn mat_mut(data: &mut [f64], rows: usize, cols: usize) -> MatMut<'_, f64> {
    MatMut::from_row_major_slice_mut(data, rows, cols)
}

/// Copies the (rows, cols) block at (row0, col0) of a row-major matrix with `stride` columns
/// into the contiguous row-major `dst`.
fn copy_block(
    dst: &mut [f64],
    src: &[f64],
    stride: usize,
    (row0, col0): (usize, usize),
    (rows, cols): (usize, usize),
) {
    for (i, row) in dst.chunks_exact_mut(cols).take(rows).enumerate() {
        let start = (row0 + i) * stride + col0;
        row.copy_from_slice(&src[start..start + cols]);
    }
}

/// dst ← −src.
pub(crate) fn copy_negated(mut dst: MatMut<'_, f64>, src: MatRef<'_, f64>) {
    for i in 0..src.nrows() {
        for j in 0..src.ncols() {
            dst[(i, j)] = -src[(i, j)];
        }
    }
}

/// A ← (A + Aᵀ)/2 for a row-major (n, n) matrix.
pub(crate) fn symmetrise(a: &mut [f64], n: usize) {
    for i in 0..n {
        for j in i + 1..n {
            let s = 0.5 * (a[i * n + j] + a[j * n + i]);
            a[i * n + j] = s;
            a[j * n + i] = s;
        }
    }
}

/// The Cholesky factor L Lᵀ of `m` in place (its lower triangle); at step t, a matrix that is
/// not positive definite is [`SweepFailure::NotPositiveDefinite`].
fn factor(m: MatMut<'_, f64>, stack: &mut MemBuffer, t: usize) -> Result<(), SweepFailure> {
    cholesky_in_place(
        m,
        Default::default(),
        Par::Seq,
        MemStack::new(stack),
        Default::default(),
    )
    .map(|_| ())
    .map_err(|_| SweepFailure::NotPositiveDefinite(t))
}
