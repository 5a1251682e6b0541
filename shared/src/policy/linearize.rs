//! The global policy's time-varying linearisation around samples, for the MDGPS C-step:
//! π̄_t(u|x) = N(K̄_t x + k̄_t, S̄_t).
//!
//! At each t the pairs (x_{n,t}, μθ(x_{n,t})) of the N samples are fitted with one Gaussian
//! (mean, covariance divided by N) and conditioned on x:
//! K̄ = Σ_ux (Σ_xx + ρ I)⁻¹, k̄ = μ_u − K̄ μ_x, S̄ = diag(policy variance) + Σ_uu − K̄ Σ_xu
//! (the policy covariance plus the regression residual). The ridge ρ keeps Σ_xx invertible
//! when there are fewer samples than state dimensions; in those unexplored directions K̄ is 0.

use crate::linalg::{cholesky_lower, cholesky_solve};
use crate::local::controller::LinearGaussianController;
use crate::local::trajectory::Trajectory;
use crate::policy::error::PolicyError;
use crate::policy::global::GlobalPolicy;
use crate::shape::Shape;

/// Default ridge ρ added to the diagonal of Σ_xx (absolute, in state units squared).
pub const DEFAULT_RIDGE: f64 = 1e-6;

impl GlobalPolicy {
    /// K̄_t, k̄_t, S̄_t per time step from `samples` (all of one shape, dX = dO); returned as a
    /// controller with `chol_covar` (upper) and `inv_covar` of S̄ filled in.
    pub fn linearize(
        &mut self,
        samples: &[Trajectory],
        ridge: f64,
    ) -> Result<LinearGaussianController, PolicyError> {
        let (t_len, dx, du) = self.check_linearize_inputs(samples, ridge)?;
        let shape = Shape::new(t_len, dx, du);
        let mut out = LinearGaussianController::zero(shape, 1.0);
        let mut w = RegressionWork::new(samples.len(), dx, du);
        for t in 0..t_len {
            self.joint_moments(samples, t, &mut w);
            w.fit_gain(ridge, t, &mut out)?;
            self.fit_covariance(t, &mut w, &mut out)?;
        }
        Ok(out)
    }

    /// (T, dX, dU) of the linearisation, after checking that `samples` is not empty, that every
    /// sample has the policy's input dimension, one horizon and finite states, and that `ridge`
    /// is finite and ≥ 0.
    fn check_linearize_inputs(
        &self,
        samples: &[Trajectory],
        ridge: f64,
    ) -> Result<(usize, usize, usize), PolicyError> {
        let first = samples
            .first()
            .ok_or(PolicyError::Empty { what: "samples" })?;
        let (t_len, dx, du) = (first.shape.t, self.d_obs(), self.du());
        if first.shape.dx != dx {
            return Err(PolicyError::Dimension {
                what: "sample state dimension dX (policy input)",
                expected: dx,
                got: first.shape.dx,
            });
        }
        for s in samples {
            for (what, expected, got) in [
                ("sample horizon T", t_len, s.shape.t),
                ("sample state dimension dX", dx, s.shape.dx),
                ("sample xs length (T·dX)", t_len * dx, s.xs.len()),
            ] {
                if expected != got {
                    return Err(PolicyError::Dimension {
                        what,
                        expected,
                        got,
                    });
                }
            }
            crate::policy::error::check_finite("sample states xs", &s.xs, dx)?;
        }
        if !(ridge.is_finite() && ridge >= 0.0) {
            return Err(PolicyError::Config {
                field: "ridge",
                reason: format!("= {ridge}, expected finite and ≥ 0"),
            });
        }
        Ok((t_len, dx, du))
    }

    /// The mean and the covariance (divided by N) of the pairs (x_{n,t}, μθ(x_{n,t})) at t,
    /// into `w`.
    fn joint_moments(&mut self, samples: &[Trajectory], t: usize, w: &mut RegressionWork) {
        let (n, dx, d) = (w.n, w.dx, w.dx + w.du);
        let RegressionWork { pts, mean, cov, .. } = w;
        for (i, sample) in samples.iter().enumerate() {
            let row = &mut pts[i * d..(i + 1) * d];
            row[..dx].copy_from_slice(sample.x(t));
            let (x, u) = row.split_at_mut(dx);
            self.mean_action(x, u);
        }
        mean.fill(0.0);
        for row in pts.chunks_exact(d) {
            mean.iter_mut().zip(row).for_each(|(m, v)| *m += v);
        }
        mean.iter_mut().for_each(|m| *m /= n as f64);
        cov.fill(0.0);
        for row in pts.chunks_exact(d) {
            for i in 0..d {
                let di = row[i] - mean[i];
                for j in 0..=i {
                    cov[i * d + j] += di * (row[j] - mean[j]);
                }
            }
        }
        for i in 0..d {
            for j in 0..=i {
                let v = cov[i * d + j] / n as f64;
                cov[i * d + j] = v;
                cov[j * d + i] = v;
            }
        }
    }

    /// S̄ = diag(policy variance) + Σ_uu − K̄ Σ_xu from the moments in `w` and the gain already
    /// in `out` at t, and its upper Cholesky factor and inverse, into `out` at t.
    fn fit_covariance(
        &self,
        t: usize,
        w: &mut RegressionWork,
        out: &mut LinearGaussianController,
    ) -> Result<(), PolicyError> {
        let (dx, du, d) = (w.dx, w.du, w.dx + w.du);
        let RegressionWork { cov, s, l_s, .. } = w;
        let gain = &out.gain[t * du * dx..(t + 1) * du * dx];
        // S̄ = diag(var) + Σ_uu − K̄ Σ_xu.
        for a in 0..du {
            for b in 0..du {
                let kxu: f64 = (0..dx)
                    .map(|i| gain[a * dx + i] * cov[i * d + dx + b])
                    .sum();
                s[a * du + b] = cov[(dx + a) * d + dx + b] - kxu;
            }
        }
        for a in 0..du {
            for b in 0..a {
                let v = 0.5 * (s[a * du + b] + s[b * du + a]);
                s[a * du + b] = v;
                s[b * du + a] = v;
            }
            s[a * du + a] += self.variance()[a];
        }
        l_s.copy_from_slice(s);
        if !cholesky_lower(l_s, du) {
            return Err(PolicyError::Linearization {
                t,
                reason: "S̄ is not positive definite",
            });
        }
        let o = t * du * du;
        out.covar[o..o + du * du].copy_from_slice(s);
        // Upper factor U = Lᵀ, so S̄ = Uᵀ U.
        for a in 0..du {
            for b in 0..du {
                out.chol_covar[o + a * du + b] = l_s[b * du + a];
            }
        }
        let inv = &mut out.inv_covar[o..o + du * du];
        inv.fill(0.0);
        for a in 0..du {
            inv[a * du + a] = 1.0;
        }
        cholesky_solve(l_s, du, inv, du);
        Ok(())
    }
}

/// Buffers of one regression linearisation, reused across the time steps.
struct RegressionWork {
    /// Number of samples, state and action dimensions.
    n: usize,
    dx: usize,
    du: usize,
    /// (N, dX + dU) row-major: x and μθ(x) of each sample.
    pts: Vec<f64>,
    /// Their mean, (dX + dU), and covariance, (dX + dU, dX + dU).
    mean: Vec<f64>,
    cov: Vec<f64>,
    /// Lower Cholesky factor of Σ_xx + ρ I, (dX, dX).
    l_xx: Vec<f64>,
    /// K̄ᵀ, (dX, dU) row-major.
    kt: Vec<f64>,
    /// S̄ and its lower Cholesky factor, (dU, dU).
    s: Vec<f64>,
    l_s: Vec<f64>,
}

impl RegressionWork {
    fn new(n: usize, dx: usize, du: usize) -> Self {
        let d = dx + du;
        Self {
            n,
            dx,
            du,
            pts: vec![0.0; n * d],
            mean: vec![0.0; d],
            cov: vec![0.0; d * d],
            l_xx: vec![0.0; dx * dx],
            kt: vec![0.0; dx * du],
            s: vec![0.0; du * du],
            l_s: vec![0.0; du * du],
        }
    }

    /// K̄ = Σ_ux (Σ_xx + ρ I)⁻¹ and k̄ = μ_u − K̄ μ_x from the moments, into `out` at t.
    fn fit_gain(
        &mut self,
        ridge: f64,
        t: usize,
        out: &mut LinearGaussianController,
    ) -> Result<(), PolicyError> {
        let (dx, du, d) = (self.dx, self.du, self.dx + self.du);
        let RegressionWork {
            mean,
            cov,
            l_xx,
            kt,
            ..
        } = self;
        // Cholesky of Σ_xx + ρ I.
        for i in 0..dx {
            for j in 0..dx {
                l_xx[i * dx + j] = cov[i * d + j] + if i == j { ridge } else { 0.0 };
            }
        }
        if !cholesky_lower(l_xx, dx) {
            return Err(PolicyError::Linearization {
                t,
                reason: "Σ_xx + ridge·I is not positive definite (raise the ridge)",
            });
        }
        // (Σ_xx + ρI) K̄ᵀ = Σ_xu.
        for i in 0..dx {
            for k in 0..du {
                kt[i * du + k] = cov[i * d + dx + k];
            }
        }
        cholesky_solve(l_xx, dx, kt, du);
        let gain = &mut out.gain[t * du * dx..(t + 1) * du * dx];
        for k in 0..du {
            for i in 0..dx {
                gain[k * dx + i] = kt[i * du + k];
            }
        }
        for k in 0..du {
            let kx: f64 = (0..dx).map(|i| gain[k * dx + i] * mean[i]).sum();
            out.bias[t * du + k] = mean[dx + k] - kx;
        }
        Ok(())
    }
}

impl GlobalPolicy {
    /// π̄_t(u|x) = N(K̄_t x + k̄_t, S̄) from the network's own derivatives: K̄_t is the mean over
    /// the samples of the Jacobian ∂μθ/∂x at x_{n,t} (through the features and the input
    /// scaling), k̄_t = mean μθ(x_{n,t}) − K̄_t mean x_{n,t}, and S̄ = diag(policy variance).
    ///
    /// Unlike [`Self::linearize`]'s regression, it is well posed with fewer samples than state
    /// dimensions (the peg's 5 samples in 26 dimensions): the regression then fits the samples'
    /// few directions and leaves arbitrary gains elsewhere, which an MDGPS C-step bounded by KL to
    /// it follows.
    pub fn linearize_jacobian(
        &self,
        samples: &[Trajectory],
    ) -> Result<LinearGaussianController, PolicyError> {
        let first = samples
            .first()
            .ok_or(PolicyError::Empty { what: "samples" })?;
        let (t_len, dx, du) = (first.shape.t, self.d_obs(), self.du());
        for s in samples {
            for (what, expected, got) in [
                ("sample state dimension dX (policy input)", dx, s.shape.dx),
                ("sample horizon T", t_len, s.shape.t),
            ] {
                if expected != got {
                    return Err(PolicyError::Dimension {
                        what,
                        expected,
                        got,
                    });
                }
            }
        }
        let layout = self.layout();
        let norm = self.normalization();
        let features = self.features();
        let (n, n_in) = (samples.len(), layout.n_inputs());
        let mut ws = crate::policy::mlp::Workspace::new(layout, n);
        let mut out = LinearGaussianController::zero(Shape::new(t_len, dx, du), 1.0);
        let mut phi = vec![0.0; n_in];
        let mut grad = vec![0.0; n * n_in];
        let mut mu = vec![0.0; n * du];
        let mut jac = vec![0.0; du * dx];
        for t in 0..t_len {
            for (i, sample) in samples.iter().enumerate() {
                features.map(sample.x(t), &mut phi);
                norm.apply(&phi, &mut ws.input_mut(n)[i * n_in..(i + 1) * n_in]);
            }
            layout.forward(self.theta(), &mut ws, n);
            mu.copy_from_slice(ws.output(n));
            jac.fill(0.0);
            for k in 0..du {
                let g = ws.output_grad_mut(n);
                g.fill(0.0);
                for i in 0..n {
                    g[i * du + k] = 1.0;
                }
                layout.input_gradient(self.theta(), &mut ws, n, &mut grad);
                for (i, sample) in samples.iter().enumerate() {
                    let gi = &grad[i * n_in..(i + 1) * n_in];
                    let row = &mut jac[k * dx..(k + 1) * dx];
                    // ∂μ/∂φ_j = ∂μ/∂input_j · scale_j, then through φ(x).
                    let d = |j: usize| gi[j] * norm.scale[j];
                    match features {
                        crate::policy::Features::State => {
                            for (j, r) in row.iter_mut().enumerate() {
                                *r += d(j) / n as f64;
                            }
                        }
                        crate::policy::Features::AngleTrig => {
                            let a = sample.x(t)[0];
                            row[0] += (-d(0) * a.sin() + d(1) * a.cos()) / n as f64;
                            for (j, r) in row.iter_mut().enumerate().skip(1) {
                                *r += d(j + 1) / n as f64;
                            }
                        }
                    }
                }
            }
            out.gain[t * du * dx..(t + 1) * du * dx].copy_from_slice(&jac);
            for k in 0..du {
                let mean_mu = (0..n).map(|i| mu[i * du + k]).sum::<f64>() / n as f64;
                let kx: f64 = (0..dx)
                    .map(|j| {
                        jac[k * dx + j] * samples.iter().map(|s| s.x(t)[j]).sum::<f64>() / n as f64
                    })
                    .sum();
                out.bias[t * du + k] = mean_mu - kx;
            }
            let o = t * du * du;
            for a in 0..du {
                let v = self.variance()[a];
                out.covar[o + a * du + a] = v;
                out.chol_covar[o + a * du + a] = v.sqrt();
                out.inv_covar[o + a * du + a] = 1.0 / v;
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A two-sample, three-step trajectory set of a 2-entry state and one action.
    fn samples() -> Vec<Trajectory> {
        let shape = Shape::new(3, 2, 1);
        [[0.3, -0.2], [1.1, 0.4]]
            .iter()
            .map(|x0| Trajectory {
                shape,
                xs: (0..3)
                    .flat_map(|t| [x0[0] + 0.2 * t as f64, x0[1] - 0.1 * t as f64])
                    .collect(),
                us: vec![0.0; 3],
                costs: vec![0.0; 3],
            })
            .collect()
    }

    #[test]
    fn the_jacobian_linearisation_matches_finite_differences_through_features_and_scaling() {
        use crate::policy::{Activation, Features, MlpLayout, Normalization};
        use crate::rng::Rng;
        for (features, n_in) in [(Features::State, 2), (Features::AngleTrig, 3)] {
            let layout = MlpLayout::with_activation(&[n_in, 8, 8, 1], Activation::Tanh).unwrap();
            let theta = layout.init(&mut Rng::new(7), 0.7);
            let norm = Normalization {
                scale: (0..n_in).map(|j| 0.5 + j as f64).collect(),
                bias: (0..n_in).map(|j| 0.1 * j as f64).collect(),
            };
            let mut policy =
                GlobalPolicy::new(features, 2, layout, theta, norm, vec![0.3]).unwrap();
            let samples = samples();
            let lin = policy.linearize_jacobian(&samples).unwrap();
            for t in 0..3 {
                // The mean over the samples of central differences of μθ.
                let mut want = [0.0; 2];
                let mut mean_mu = 0.0;
                let mut mean_x = [0.0; 2];
                for s in &samples {
                    let x = s.x(t).to_vec();
                    let mut u = [0.0];
                    policy.mean_action(&x, &mut u);
                    mean_mu += u[0] / 2.0;
                    for j in 0..2 {
                        mean_x[j] += x[j] / 2.0;
                        let (mut hi, mut lo) = (x.clone(), x.clone());
                        hi[j] += 1e-6;
                        lo[j] -= 1e-6;
                        let (mut uh, mut ul) = ([0.0], [0.0]);
                        policy.mean_action(&hi, &mut uh);
                        policy.mean_action(&lo, &mut ul);
                        want[j] += (uh[0] - ul[0]) / 2e-6 / 2.0;
                    }
                }
                for (j, w) in want.iter().enumerate() {
                    let got = lin.gain[t * 2 + j];
                    assert!(
                        (got - w).abs() < 1e-6,
                        "{features:?} t {t} K[{j}] {got} vs {w}"
                    );
                }
                let bias = mean_mu - want[0] * mean_x[0] - want[1] * mean_x[1];
                assert!((lin.bias[t] - bias).abs() < 1e-6);
                assert_eq!(lin.covar[t], 0.3);
                assert!((lin.inv_covar[t] - 1.0 / 0.3).abs() < 1e-12);
            }
        }
    }
}
