//! A global dynamics model fitted to a task's own transitions: random-Fourier-feature ridge
//! regression of the step Δx = x′ − x on z(x, u) (docs/design.md §4, "the learned-model
//! teacher").
//!
//! z = [φ(x) ⊙ s, clip(u, ±l) / l]: the policy's input features φ (the state, or [cos θ, sin θ,
//! …] for an angle), scaled by `input_scale` s, and the action over its limit l. The features
//! are ψ(z) = √(2/D) cos(Wᵀ z + b), W ~ N(0, 1/ℓ²), b ~ U(0, 2π), an approximation of a
//! Gaussian-kernel regression of length-scale ℓ. The weights θ solve the ridge problem
//! (ΨᵀΨ + λ I) θ = Ψᵀ Y on the standardised targets, so the model is linear in θ and its fit is
//! one D × D Cholesky solve. The model knows nothing of the system's equations.

// Row-major matrix arithmetic by index reads as the maths it writes out.
#![allow(clippy::needless_range_loop)]

use thiserror::Error;

use crate::linalg::{cholesky_lower, cholesky_solve};
use crate::model::features::Features;
use crate::rng::Rng;

/// The model could not be fitted.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ModelError {
    /// No transitions to fit.
    #[error("the model has no transitions to fit")]
    Empty,
    /// A transition holds a NaN or an infinity.
    #[error("transition {index} holds a non-finite value; the model fits finite data only")]
    NonFinite {
        /// The transition.
        index: usize,
    },
    /// The ridge system is not positive definite (numerically: a `ridge` too small).
    #[error("the model's ridge system is not positive definite; raise [model] ridge")]
    NotPositiveDefinite,
}

/// How the model's inputs and features are built.
#[derive(Debug, Clone, PartialEq)]
pub struct RffSpec {
    /// dX.
    pub dx: usize,
    /// dU.
    pub du: usize,
    /// φ of the state.
    pub features: Features,
    /// s, one per entry of φ (empty: 1).
    pub input_scale: Vec<f64>,
    /// l, the action limits (a non-finite limit: the action enters unscaled and unclipped).
    pub limits: Vec<f64>,
    /// D, the random features.
    pub count: usize,
    /// ℓ, the length-scale.
    pub length_scale: f64,
    /// λ, the ridge on θ.
    pub ridge: f64,
}

/// A fitted model x′ = x + Δ(x, u).
#[derive(Debug, Clone, PartialEq)]
pub struct RffModel {
    spec: RffSpec,
    /// dim z.
    dz: usize,
    /// W, (dz × D) row-major.
    w: Vec<f64>,
    /// b, (D).
    b: Vec<f64>,
    /// √(2/D).
    c: f64,
    /// θ, (D × dX) row-major, on standardised targets.
    theta: Vec<f64>,
    /// The targets' mean and standard deviation per entry of Δx.
    y_mean: Vec<f64>,
    y_std: Vec<f64>,
    /// Per-step corrections r_t ((T − 1) × dX) added by [`Self::predict_at`]; empty: none.
    offsets: Vec<f64>,
}

impl RffModel {
    /// Fits the model to N transitions: `xs` and `next` (N × dX) and `us` (N × dU), row-major.
    /// The random features are drawn from `seed`.
    pub fn fit(
        spec: &RffSpec,
        xs: &[f64],
        us: &[f64],
        next: &[f64],
        seed: u64,
    ) -> Result<Self, ModelError> {
        let (dx, du, d) = (spec.dx, spec.du, spec.count);
        let n = xs.len() / dx.max(1);
        if n == 0 {
            return Err(ModelError::Empty);
        }
        if let Some(i) = (0..n).find(|&i| {
            xs[i * dx..(i + 1) * dx]
                .iter()
                .chain(&us[i * du..(i + 1) * du])
                .chain(&next[i * dx..(i + 1) * dx])
                .any(|v| !v.is_finite())
        }) {
            return Err(ModelError::NonFinite { index: i });
        }
        let dz = spec.features.dim(dx) + du;
        let mut rng = Rng::new(seed);
        let w: Vec<f64> = (0..dz * d)
            .map(|_| rng.normal() / spec.length_scale)
            .collect();
        let b: Vec<f64> = (0..d)
            .map(|_| rng.uniform() * std::f64::consts::TAU)
            .collect();
        let mut model = Self {
            spec: spec.clone(),
            dz,
            w,
            b,
            c: (2.0 / d as f64).sqrt(),
            theta: vec![0.0; d * dx],
            y_mean: vec![0.0; dx],
            y_std: vec![1.0; dx],
            offsets: Vec::new(),
        };
        // Standardised targets Y = (Δx − mean) / std.
        let mut y = vec![0.0; n * dx];
        for i in 0..n {
            for k in 0..dx {
                y[i * dx + k] = next[i * dx + k] - xs[i * dx + k];
            }
        }
        for k in 0..dx {
            let mean = (0..n).map(|i| y[i * dx + k]).sum::<f64>() / n as f64;
            let var = (0..n).map(|i| (y[i * dx + k] - mean).powi(2)).sum::<f64>() / n as f64;
            model.y_mean[k] = mean;
            model.y_std[k] = var.sqrt() + 1e-8;
        }
        for i in 0..n {
            for k in 0..dx {
                y[i * dx + k] = (y[i * dx + k] - model.y_mean[k]) / model.y_std[k];
            }
        }
        // The normal equations (ΨᵀΨ + λI) θ = Ψᵀ Y.
        let mut gram = vec![0.0; d * d];
        let mut rhs = vec![0.0; d * dx];
        let mut z = vec![0.0; dz];
        let mut psi = vec![0.0; d];
        for i in 0..n {
            model.inputs(&xs[i * dx..(i + 1) * dx], &us[i * du..(i + 1) * du], &mut z);
            model.features(&z, &mut psi);
            for r in 0..d {
                let pr = psi[r];
                let row = &mut gram[r * d..(r + 1) * d];
                for (g, &pc) in row[..=r].iter_mut().zip(&psi[..=r]) {
                    *g += pr * pc;
                }
                for k in 0..dx {
                    rhs[r * dx + k] += pr * y[i * dx + k];
                }
            }
        }
        for r in 0..d {
            gram[r * d + r] += spec.ridge;
        }
        if !cholesky_lower(&mut gram, d) {
            return Err(ModelError::NotPositiveDefinite);
        }
        cholesky_solve(&gram, d, &mut rhs, dx);
        model.theta = rhs;
        Ok(model)
    }

    /// dX, dU.
    pub fn dims(&self) -> (usize, usize) {
        (self.spec.dx, self.spec.du)
    }

    /// z(x, u) into `z`.
    fn inputs(&self, x: &[f64], u: &[f64], z: &mut [f64]) {
        let nf = self.dz - self.spec.du;
        self.spec.features.map(x, &mut z[..nf]);
        for (j, v) in z[..nf].iter_mut().enumerate() {
            *v *= self.spec.input_scale.get(j).copied().unwrap_or(1.0);
        }
        for (j, &uj) in u.iter().enumerate() {
            let l = self.spec.limits.get(j).copied().unwrap_or(f64::INFINITY);
            z[nf + j] = if l.is_finite() {
                uj.clamp(-l, l) / l
            } else {
                uj
            };
        }
    }

    /// The arguments Wᵀz + b of the cosines, into `a` (D).
    fn arguments(&self, z: &[f64], a: &mut [f64]) {
        let d = self.spec.count;
        a.copy_from_slice(&self.b);
        for (j, &zj) in z.iter().enumerate() {
            for (ai, wi) in a.iter_mut().zip(&self.w[j * d..(j + 1) * d]) {
                *ai += zj * wi;
            }
        }
    }

    /// ψ(z) into `psi` (D).
    fn features(&self, z: &[f64], psi: &mut [f64]) {
        self.arguments(z, psi);
        for p in psi.iter_mut() {
            *p = self.c * cos(*p);
        }
    }

    /// Δ(x, u) into `delta` (dX).
    pub fn predict(&self, x: &[f64], u: &[f64], delta: &mut [f64]) {
        let mut scratch = Scratch::new(self);
        self.predict_with(x, u, delta, &mut scratch);
    }

    /// [`Self::predict`] with caller-held buffers.
    pub fn predict_with(&self, x: &[f64], u: &[f64], delta: &mut [f64], s: &mut Scratch) {
        let dx = self.spec.dx;
        self.inputs(x, u, &mut s.z);
        self.features(&s.z, &mut s.a);
        delta.fill(0.0);
        for (r, &p) in s.a.iter().enumerate() {
            for (dk, th) in delta.iter_mut().zip(&self.theta[r * dx..(r + 1) * dx]) {
                *dk += p * th;
            }
        }
        for k in 0..dx {
            delta[k] = delta[k] * self.y_std[k] + self.y_mean[k];
        }
    }

    /// The prediction at step t: Δ(x, u) plus the step's correction r_t, if the model has been
    /// [corrected](Self::correct_along) (the Jacobians are the model's own either way).
    pub fn predict_at(&self, t: usize, x: &[f64], u: &[f64], delta: &mut [f64], s: &mut Scratch) {
        self.predict_with(x, u, delta, s);
        let dx = self.spec.dx;
        if let Some(r) = self.offsets.get(t * dx..(t + 1) * dx) {
            for (d, r) in delta.iter_mut().zip(r) {
                *d += r;
            }
        }
    }

    /// Corrects the model along a real trajectory (`xs`, T × dX; `us`, T × dU): r_t = x_{t+1} −
    /// x_t − Δ(x_t, u_t), so that [`Self::predict_at`] reproduces it exactly from its actions
    /// (Abbeel, Quigley & Ng, "Using inaccurate models in reinforcement learning", 2006).
    pub fn correct_along(&mut self, xs: &[f64], us: &[f64]) {
        let (dx, du) = (self.spec.dx, self.spec.du);
        let t_len = xs.len() / dx.max(1);
        let mut s = Scratch::new(self);
        let mut delta = vec![0.0; dx];
        let mut offsets = vec![0.0; t_len.saturating_sub(1) * dx];
        for t in 0..t_len.saturating_sub(1) {
            self.predict_with(
                &xs[t * dx..(t + 1) * dx],
                &us[t * du..(t + 1) * du],
                &mut delta,
                &mut s,
            );
            for k in 0..dx {
                offsets[t * dx + k] = xs[(t + 1) * dx + k] - xs[t * dx + k] - delta[k];
            }
        }
        self.offsets = offsets;
    }

    /// Δ(x, u) and its Jacobians: `dfdx` = ∂Δ/∂x (dX × dX) and `dfdu` = ∂Δ/∂u (dX × dU),
    /// row-major. Inside the action limits (outside them the clip makes ∂Δ/∂u zero, which
    /// the planner never reaches: it keeps its actions inside).
    pub fn jacobian_with(
        &self,
        x: &[f64],
        u: &[f64],
        delta: &mut [f64],
        dfdx: &mut [f64],
        dfdu: &mut [f64],
        s: &mut Scratch,
    ) {
        let (dx, du, d) = (self.spec.dx, self.spec.du, self.spec.count);
        let nf = self.dz - du;
        self.inputs(x, u, &mut s.z);
        self.arguments(&s.z, &mut s.a);
        delta.fill(0.0);
        // dz: ∂Δ_k/∂z_j = std_k Σ_r W[j, r] (−c sin a_r) θ[r, k].
        s.dz.fill(0.0);
        for r in 0..d {
            let (sin, cos) = sin_cos(s.a[r]);
            let p = self.c * cos;
            let q = -self.c * sin;
            let th = &self.theta[r * dx..(r + 1) * dx];
            for k in 0..dx {
                delta[k] += p * th[k];
            }
            for j in 0..self.dz {
                let wq = self.w[j * d + r] * q;
                for k in 0..dx {
                    s.dz[k * self.dz + j] += wq * th[k];
                }
            }
        }
        for k in 0..dx {
            delta[k] = delta[k] * self.y_std[k] + self.y_mean[k];
            for j in 0..self.dz {
                s.dz[k * self.dz + j] *= self.y_std[k];
            }
        }
        // Through z(x, u): ∂z/∂x of the features (scaled), ∂z/∂u = 1/l.
        let scale = |j: usize| self.spec.input_scale.get(j).copied().unwrap_or(1.0);
        dfdx.fill(0.0);
        for k in 0..dx {
            let row = &s.dz[k * self.dz..(k + 1) * self.dz];
            match self.spec.features {
                Features::State => {
                    for i in 0..dx {
                        dfdx[k * dx + i] = row[i] * scale(i);
                    }
                }
                Features::AngleTrig => {
                    let (sin, cos) = x[0].sin_cos();
                    dfdx[k * dx] = -row[0] * scale(0) * sin + row[1] * scale(1) * cos;
                    for i in 1..dx {
                        dfdx[k * dx + i] = row[i + 1] * scale(i + 1);
                    }
                }
            }
            for j in 0..du {
                let l = self.spec.limits.get(j).copied().unwrap_or(f64::INFINITY);
                let inside = !l.is_finite() || u[j].abs() <= l;
                let dzdu = if !l.is_finite() {
                    1.0
                } else if inside {
                    1.0 / l
                } else {
                    0.0
                };
                dfdu[k * du + j] = row[nf + j] * dzdu;
            }
        }
    }
}

/// a − 2π · round(a / 2π), in [−π, π].
fn reduce(a: f64) -> f64 {
    const TAU: f64 = std::f64::consts::TAU;
    // Round to nearest by the 1.5 · 2⁵² trick (exact for |a| < 2⁵¹ · 2π): no library call, so
    // the loops that call this vectorise.
    const MAGIC: f64 = 6_755_399_441_055_744.0;
    let n = (a * (1.0 / TAU) + MAGIC) - MAGIC;
    a - TAU * n
}

/// 1/(2k)! for k = 0..=12 (the cosine's Taylor coefficients, signs apart).
const COS: [f64; 13] = {
    let mut c = [1.0; 13];
    let mut k = 1;
    while k < 13 {
        c[k] = c[k - 1] / ((2 * k) as f64 * (2 * k - 1) as f64);
        k += 1;
    }
    c
};

/// 1/(2k+1)! for k = 0..=12 (the sine's).
const SIN: [f64; 13] = {
    let mut c = [1.0; 13];
    let mut k = 1;
    while k < 13 {
        c[k] = c[k - 1] / ((2 * k) as f64 * (2 * k + 1) as f64);
        k += 1;
    }
    c
};

/// cos a by its Taylor series to r²⁴ on the reduced r ∈ [−π, π] (remainder π²⁶/26! < 3e-14):
/// branch-free, so the feature loops vectorise; the model evaluates millions of these a plan.
fn cos(a: f64) -> f64 {
    let r = reduce(a);
    let r2 = r * r;
    let mut acc = 0.0;
    for k in (0..13).rev() {
        acc = acc * -r2 + COS[k];
    }
    acc
}

/// (sin a, cos a) by their Taylor series to r²⁵ and r²⁴ on the reduced r (see [`cos`]).
fn sin_cos(a: f64) -> (f64, f64) {
    let r = reduce(a);
    let r2 = r * r;
    let (mut s, mut c) = (0.0, 0.0);
    for k in (0..13).rev() {
        c = c * -r2 + COS[k];
        s = s * -r2 + SIN[k];
    }
    (r * s, c)
}

/// Buffers of one thread's predictions.
#[derive(Debug, Clone)]
pub struct Scratch {
    z: Vec<f64>,
    a: Vec<f64>,
    dz: Vec<f64>,
}

impl Scratch {
    /// Buffers sized for `model`.
    pub fn new(model: &RffModel) -> Self {
        Self {
            z: vec![0.0; model.dz],
            a: vec![0.0; model.spec.count],
            dz: vec![0.0; model.spec.dx * model.dz],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(features: Features, count: usize) -> RffSpec {
        RffSpec {
            dx: 2,
            du: 1,
            features,
            input_scale: vec![1.0, 1.0, 0.125],
            limits: vec![2.0],
            count,
            length_scale: 1.5,
            ridge: 1e-3,
        }
    }

    /// Transitions of a smooth system (not in the model's span).
    fn data(n: usize, seed: u64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let mut r = Rng::new(seed);
        let (mut xs, mut us, mut next) = (vec![], vec![], vec![]);
        for _ in 0..n {
            let x = [r.uniform_in(-4.0, 4.0), r.uniform_in(-6.0, 6.0)];
            let u = r.uniform_in(-2.0, 2.0);
            let v = x[1] + 0.05 * (15.0 * x[0].sin() + 3.0 * u);
            xs.extend_from_slice(&x);
            us.push(u);
            next.extend_from_slice(&[x[0] + 0.05 * v, v]);
        }
        (xs, us, next)
    }

    #[test]
    fn the_series_sine_and_cosine_match_the_library_ones() {
        let mut worst: f64 = 0.0;
        for i in 0..=200_000 {
            let a = -80.0 + 160.0 * i as f64 / 200_000.0;
            let (s, c) = sin_cos(a);
            worst = worst
                .max((s - a.sin()).abs())
                .max((c - a.cos()).abs())
                .max((cos(a) - a.cos()).abs());
        }
        assert!(worst < 1e-11, "{worst}");
    }

    /// The fit is the ridge solution: at θ̂ the objective ‖Ψθ − Y‖² + λ‖θ‖² on the
    /// standardised targets is stationary, Ψᵀ(Ψθ̂ − Y) + λθ̂ = 0 (the normal equations, checked
    /// through the model's own predictions), and moving θ̂ in any direction costs.
    #[test]
    fn the_fit_solves_the_ridge_problem() {
        let sp = RffSpec {
            ridge: 0.5,
            ..spec(Features::AngleTrig, 30)
        };
        let (xs, us, next) = data(400, 1);
        let fit = RffModel::fit(&sp, &xs, &us, &next, 9).unwrap();
        let n = 400;
        let mut grad = vec![0.0; 30 * 2];
        let (mut z, mut psi, mut d) = (vec![0.0; 4], vec![0.0; 30], [0.0; 2]);
        let objective = |m: &RffModel| {
            let mut total = 0.0;
            let mut e = [0.0; 2];
            for i in 0..n {
                m.predict(&xs[i * 2..i * 2 + 2], &us[i..i + 1], &mut e);
                for k in 0..2 {
                    let y = next[i * 2 + k] - xs[i * 2 + k];
                    total += ((e[k] - y) / m.y_std[k]).powi(2);
                }
            }
            total + sp.ridge * m.theta.iter().map(|t| t * t).sum::<f64>()
        };
        for i in 0..n {
            fit.inputs(&xs[i * 2..i * 2 + 2], &us[i..i + 1], &mut z);
            fit.features(&z, &mut psi);
            fit.predict(&xs[i * 2..i * 2 + 2], &us[i..i + 1], &mut d);
            for k in 0..2 {
                let y = next[i * 2 + k] - xs[i * 2 + k];
                let r = (d[k] - y) / fit.y_std[k];
                for (g, p) in grad.iter_mut().skip(k).step_by(2).zip(&psi) {
                    *g += p * r;
                }
            }
        }
        let worst = grad
            .iter()
            .zip(&fit.theta)
            .map(|(g, t)| (g + sp.ridge * t).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-8, "normal equations off by {worst}");
        let base = objective(&fit);
        let mut r = Rng::new(5);
        for _ in 0..5 {
            let mut moved = fit.clone();
            moved.theta.iter_mut().for_each(|t| *t += 1e-3 * r.normal());
            assert!(objective(&moved) > base);
        }
    }

    #[test]
    fn a_smooth_system_is_learned_from_its_transitions() {
        let sp = spec(Features::AngleTrig, 200);
        let (xs, us, next) = data(1500, 2);
        let model = RffModel::fit(&sp, &xs, &us, &next, 3).unwrap();
        let (tx, tu, tn) = data(200, 4);
        let mut d = [0.0; 2];
        let mut worst: f64 = 0.0;
        for i in 0..200 {
            model.predict(&tx[i * 2..i * 2 + 2], &tu[i..i + 1], &mut d);
            worst = worst.max((tx[i * 2 + 1] + d[1] - tn[i * 2 + 1]).abs());
        }
        // θ̇ moves by up to 0.05 · (15 + 6) ≈ 1 a step; the held-out error is a few percent.
        assert!(worst < 0.05, "held-out error {worst}");
    }

    /// Corrected along a trajectory of the true system (one the model was not fitted to), the
    /// model steps it exactly from its own states and actions (to rounding), while before the
    /// correction, and at a step past the correction's end, it is off by its fit error.
    #[test]
    fn the_corrected_model_reproduces_the_trajectory_it_was_corrected_along() {
        let sp = spec(Features::AngleTrig, 50);
        let (xs, us, next) = data(300, 11);
        let mut model = RffModel::fit(&sp, &xs, &us, &next, 12).unwrap();
        // A rollout of the true system of `data` under smooth actions.
        let t_len = 40;
        let (mut txs, mut tus): (Vec<f64>, Vec<f64>) = (vec![0.3, 0.0], Vec::new());
        for t in 0..t_len {
            let u = 1.5 * (0.2 * t as f64).sin();
            tus.push(u);
            if t + 1 < t_len {
                let (th, om) = (txs[2 * t], txs[2 * t + 1]);
                let v = om + 0.05 * (15.0 * th.sin() + 3.0 * u);
                txs.extend_from_slice(&[th + 0.05 * v, v]);
            }
        }
        let mut s = Scratch::new(&model);
        let mut d = [0.0; 2];
        let off = |model: &RffModel, s: &mut Scratch, d: &mut [f64; 2], t: usize| {
            model.predict_at(t, &txs[2 * t..2 * t + 2], &tus[t..t + 1], d, s);
            (0..2)
                .map(|k| (txs[2 * t + k] + d[k] - txs[2 * (t + 1) + k]).abs())
                .fold(0.0, f64::max)
        };
        let before = (0..t_len - 1)
            .map(|t| off(&model, &mut s, &mut d, t))
            .fold(0.0, f64::max);
        assert!(before > 1e-4, "the fit alone is off by {before}");
        model.correct_along(&txs, &tus);
        for t in 0..t_len - 1 {
            let e = off(&model, &mut s, &mut d, t);
            assert!(e < 1e-12, "step {t}: {e}");
        }
        // Past the corrected steps the prediction is the model's own.
        let (x, u) = ([0.1, 0.2], [0.5]);
        let mut own = [0.0; 2];
        model.predict_with(&x, &u, &mut own, &mut s);
        model.predict_at(t_len, &x, &u, &mut d, &mut s);
        assert_eq!(own, d);
    }

    #[test]
    fn the_jacobians_match_finite_differences() {
        for features in [Features::State, Features::AngleTrig] {
            let sp = spec(features, 50);
            let (xs, us, next) = data(300, 6);
            let model = RffModel::fit(&sp, &xs, &us, &next, 7).unwrap();
            let mut s = Scratch::new(&model);
            let mut r = Rng::new(8);
            for _ in 0..20 {
                let x = [r.uniform_in(-3.0, 3.0), r.uniform_in(-5.0, 5.0)];
                let u = [r.uniform_in(-1.9, 1.9)];
                let (mut d, mut fx, mut fu) = ([0.0; 2], [0.0; 4], [0.0; 2]);
                model.jacobian_with(&x, &u, &mut d, &mut fx, &mut fu, &mut s);
                let mut p = [0.0; 2];
                model.predict(&x, &u, &mut p);
                assert!((p[0] - d[0]).abs() < 1e-12 && (p[1] - d[1]).abs() < 1e-12);
                let h = 1e-6;
                let (mut lo, mut hi) = ([0.0; 2], [0.0; 2]);
                for i in 0..2 {
                    let (mut a, mut b) = (x, x);
                    a[i] -= h;
                    b[i] += h;
                    model.predict(&a, &u, &mut lo);
                    model.predict(&b, &u, &mut hi);
                    for k in 0..2 {
                        let fd = (hi[k] - lo[k]) / (2.0 * h);
                        assert!(
                            (fd - fx[k * 2 + i]).abs() < 1e-6,
                            "{features:?} dx {fd} {fx:?}"
                        );
                    }
                }
                model.predict(&x, &[u[0] - h], &mut lo);
                model.predict(&x, &[u[0] + h], &mut hi);
                for k in 0..2 {
                    let fd = (hi[k] - lo[k]) / (2.0 * h);
                    assert!((fd - fu[k]).abs() < 1e-6, "du {fd} {fu:?}");
                }
            }
        }
    }

    #[test]
    fn bad_data_is_refused_with_its_index() {
        let sp = spec(Features::State, 10);
        assert_eq!(RffModel::fit(&sp, &[], &[], &[], 1), Err(ModelError::Empty));
        let (xs, us, mut next) = data(5, 1);
        next[7] = f64::NAN;
        assert_eq!(
            RffModel::fit(&sp, &xs, &us, &next, 1),
            Err(ModelError::NonFinite { index: 3 })
        );
    }
}
