//! The PI² C-step: path-integral policy improvement of a linear-Gaussian controller's
//! feedforward terms under a REPS-like KL bound per time step (Theodorou et al. 2010; the PI²
//! local optimiser of path-integral GPS, Chebotar et al. 2017). It needs no dynamics model:
//! only the samples and their costs.
//!
//! At every step t, with the samples' feedforward actions f_i = u_i,t − K_t x_i,t and their
//! costs-to-go S_i = Σ_{τ ≥ t} ℓ_i,τ normalised to [0, 1]:
//! - the temperature η minimises the dual g(η) = η ε + η log((1/N) Σ_i exp(−S_i / η)) over
//!   η ≥ `min_temperature`, so that the weights p_i ∝ exp(−S_i / η) are at KL(p ‖ uniform) ≤ ε;
//! - k_t = Σ p_i f_i, C_t = Σ p_i (f_i − k_t)(f_i − k_t)ᵀ (weighted maximum likelihood);
//! - with `covariance_damping` d > 0, C_t is instead the old one scaled by
//!   (tr(C_old⁻¹ C_t) / dU)^(1/d), which keeps exploration from collapsing in one step.
//!
//! K_t is kept: PI² improves what is applied along the trajectory, the LQR adds feedback.

use smtgps_sim::params::{ParamError, non_negative, positive};

use crate::cost::Cost;
use crate::linalg::{cholesky_lower, cholesky_solve};
use crate::local::controller::LinearGaussianController;

/// The PI² step's settings, `[ilqr] pi2_*` (GPS reference defaults: ε = 1, d = 2, η ≥ 1e-3).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pi2Params {
    /// ε, the KL bound of the sample weights per step (nats).
    pub kl_threshold: f64,
    /// d: the new C is the old one × (tr(C_old⁻¹ C_ml) / dU)^(1/d) (0: C = C_ml itself).
    pub covariance_damping: f64,
    /// Lower bound of η (on costs-to-go normalised to [0, 1]).
    pub min_temperature: f64,
}

impl Default for Pi2Params {
    fn default() -> Self {
        Self {
            kl_threshold: 1.0,
            covariance_damping: 2.0,
            min_temperature: 1e-3,
        }
    }
}

impl Pi2Params {
    /// Checks every value's range; the error names the key.
    pub fn validate(&self) -> Result<(), ParamError> {
        positive("pi2_kl_threshold", self.kl_threshold)?;
        non_negative("pi2_covariance_damping", self.covariance_damping)?;
        positive("pi2_min_temperature", self.min_temperature)
    }
}

/// Why a PI² step failed.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum Pi2Error {
    /// Fewer than two samples, or a sample of the wrong length.
    #[error("PI² needs at least 2 samples of the controller's shape; got {0}")]
    Samples(String),
    /// The new covariance of step t is not positive definite.
    #[error(
        "PI² step t = {0}: the new covariance is not positive definite (samples without spread; raise the controller's variance)"
    )]
    Covariance(usize),
}

/// The dual g(η) = η ε + η log((1/N) Σ exp(−S_i / η)) of costs `s` (min 0), computed stably.
pub fn dual(s: &[f64], eta: f64, kl: f64) -> f64 {
    let n = s.len() as f64;
    let min = s.iter().copied().fold(f64::INFINITY, f64::min);
    let sum: f64 = s.iter().map(|v| (-(v - min) / eta).exp()).sum();
    eta * kl + eta * (sum / n).ln() - min
}

/// The η ≥ `min_eta` minimising [`dual`]: golden-section search on log η (g is convex in η).
pub fn temperature(s: &[f64], kl: f64, min_eta: f64) -> f64 {
    let (mut a, mut b) = (min_eta.ln(), 1e6f64.ln().max(min_eta.ln() + 1.0));
    let g = |le: f64| dual(s, le.exp(), kl);
    let r = 0.5 * (5f64.sqrt() - 1.0);
    let (mut c, mut d) = (b - r * (b - a), a + r * (b - a));
    let (mut gc, mut gd) = (g(c), g(d));
    for _ in 0..200 {
        if gc <= gd {
            b = d;
            d = c;
            gd = gc;
            c = b - r * (b - a);
            gc = g(c);
        } else {
            a = c;
            c = d;
            gc = gd;
            d = a + r * (b - a);
            gd = g(d);
        }
    }
    // The bound itself when the minimum sits on it.
    let best = 0.5 * (a + b);
    if g(min_eta.ln()) <= g(best) {
        min_eta
    } else {
        best.exp()
    }
}

/// The weights p_i ∝ exp(−S_i / η), summing to 1.
pub fn weights(s: &[f64], eta: f64) -> Vec<f64> {
    let mut p = Vec::with_capacity(s.len());
    weights_into(s, eta, &mut p);
    p
}

/// [`weights`] into `p` (cleared first), without allocating once `p` has the capacity.
fn weights_into(s: &[f64], eta: f64, p: &mut Vec<f64>) {
    let min = s.iter().copied().fold(f64::INFINITY, f64::min);
    p.clear();
    p.extend(s.iter().map(|v| (-(v - min) / eta).exp()));
    let total: f64 = p.iter().sum();
    p.iter_mut().for_each(|v| *v /= total);
}

/// Costs-to-go of one step normalised to [0, 1] as the reference does: (S − min) / (max − min + 1e-5).
fn normalised(s: &mut [f64]) {
    let min = s.iter().copied().fold(f64::INFINITY, f64::min);
    let max = s.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    for v in s.iter_mut() {
        *v = (*v - min) / (max - min + 1e-5);
    }
}

/// One PI² step from `controller` given its samples (each one's T × dX states and T × dU
/// actions), their per-step costs evaluated with `cost`.
pub fn pi2_step(
    samples: &[(&[f64], &[f64])],
    cost: &dyn Cost,
    controller: &LinearGaussianController,
    params: &Pi2Params,
) -> Result<LinearGaussianController, Pi2Error> {
    let shape = controller.shape;
    let (t_len, dx, du) = (shape.t, shape.dx, shape.du);
    let n = samples.len();
    if n < 2
        || samples
            .iter()
            .any(|(xs, us)| xs.len() != t_len * dx || us.len() != t_len * du)
    {
        return Err(Pi2Error::Samples(format!(
            "{n} sample(s) for T = {t_len}, dX = {dx}, dU = {du}"
        )));
    }
    // Per-step costs, then costs-to-go S[i][t] = Σ_{τ ≥ t} ℓ_i,τ.
    let mut to_go = vec![0.0; n * t_len];
    for (i, (xs, us)) in samples.iter().enumerate() {
        let mut acc = 0.0;
        for t in (0..t_len).rev() {
            acc += cost.value(
                &xs[t * dx..(t + 1) * dx],
                &us[t * du..(t + 1) * du],
                t_len - 1 - t,
            );
            to_go[i * t_len + t] = acc;
        }
    }
    let mut out = controller.clone();
    // Buffers of one step, reused across the steps.
    let mut s = vec![0.0; n];
    let mut ffw = vec![0.0; n * du];
    let mut mean = vec![0.0; du];
    let mut cov = vec![0.0; du * du];
    let mut lower = vec![0.0; du * du];
    let mut inv = vec![0.0; du * du];
    let mut p = Vec::with_capacity(n);
    for t in 0..t_len {
        for i in 0..n {
            s[i] = to_go[i * t_len + t];
            let (x, u) = (
                &samples[i].0[t * dx..(t + 1) * dx],
                &samples[i].1[t * du..(t + 1) * du],
            );
            for a in 0..du {
                let k_row = &controller.gain[(t * du + a) * dx..(t * du + a + 1) * dx];
                ffw[i * du + a] = u[a] - k_row.iter().zip(x).map(|(k, x)| k * x).sum::<f64>();
            }
        }
        normalised(&mut s);
        let eta = temperature(&s, params.kl_threshold, params.min_temperature);
        weights_into(&s, eta, &mut p);
        mean.fill(0.0);
        for i in 0..n {
            for a in 0..du {
                mean[a] += p[i] * ffw[i * du + a];
            }
        }
        cov.fill(0.0);
        for i in 0..n {
            for a in 0..du {
                for b in 0..du {
                    cov[a * du + b] +=
                        p[i] * (ffw[i * du + a] - mean[a]) * (ffw[i * du + b] - mean[b]);
                }
            }
        }
        let block = t * du * du..(t + 1) * du * du;
        if params.covariance_damping > 0.0 {
            // tr(C_old⁻¹ C_ml) / dU, with C_old⁻¹ the controller's own precision.
            let inv_old = &controller.inv_covar[block.clone()];
            let trace: f64 = (0..du)
                .flat_map(|a| (0..du).map(move |b| (a, b)))
                .map(|(a, b)| inv_old[a * du + b] * cov[b * du + a])
                .sum();
            let mult = (trace / du as f64)
                .max(0.0)
                .powf(1.0 / params.covariance_damping);
            for (c, old) in cov.iter_mut().zip(&controller.covar[block.clone()]) {
                *c = mult * old;
            }
        }
        lower.copy_from_slice(&cov);
        if !cholesky_lower(&mut lower, du) {
            return Err(Pi2Error::Covariance(t));
        }
        inv.fill(0.0);
        for a in 0..du {
            inv[a * du + a] = 1.0;
        }
        cholesky_solve(&lower, du, &mut inv, du);
        out.bias[t * du..(t + 1) * du].copy_from_slice(&mean);
        out.covar[block.clone()].copy_from_slice(&cov);
        out.inv_covar[block.clone()].copy_from_slice(&inv);
        for a in 0..du {
            for b in 0..du {
                out.chol_covar[t * du * du + a * du + b] = lower[b * du + a];
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cost::{PendulumCost, PendulumCostParams};
    use crate::shape::Shape;

    fn kl_from_uniform(p: &[f64]) -> f64 {
        let n = p.len() as f64;
        p.iter()
            .filter(|&&v| v > 0.0)
            .map(|v| v * (v * n).ln())
            .sum()
    }

    #[test]
    fn the_temperature_puts_the_weights_at_the_kl_bound() {
        // At the dual's interior minimum, dg/dη = 0 ⇔ KL(p ‖ uniform) = ε (REPS).
        let s = [0.0, 0.1, 0.35, 0.5, 0.8, 1.0];
        for kl in [0.05, 0.2, 0.5] {
            let eta = temperature(&s, kl, 1e-6);
            let p = weights(&s, eta);
            assert!((p.iter().sum::<f64>() - 1.0).abs() < 1e-12);
            let got = kl_from_uniform(&p);
            assert!((got - kl).abs() < 1e-6, "ε {kl}: KL {got} at η {eta}");
            // The minimum: the dual is higher on either side.
            assert!(dual(&s, eta * 1.01, kl) >= dual(&s, eta, kl) - 1e-12);
            assert!(dual(&s, eta * 0.99, kl) >= dual(&s, eta, kl) - 1e-12);
        }
        // A bound above log N (all weight on one sample is KL = log 6 ≈ 1.79) is not active:
        // η falls to its lower bound.
        assert_eq!(temperature(&s, 5.0, 1e-3), 1e-3);
    }

    #[test]
    fn the_step_is_a_weighted_mean_of_the_feedforward_actions() {
        // T = 1, dX = 2, dU = 1, K = [1, 0]: f_i = u_i − x_i,0. The pendulum cost at the last
        // step (to_go 0) ranks the samples; the weights follow from the normalised costs.
        let shape = Shape::new(1, 2, 1);
        let mut c = LinearGaussianController::zero(shape, 0.5);
        c.gain[0] = 1.0;
        let xs = [[0.1, 0.0], [0.5, 0.0], [1.0, 0.0]];
        let us = [[0.3], [0.2], [-0.4]];
        let samples: Vec<(&[f64], &[f64])> =
            xs.iter().zip(&us).map(|(x, u)| (&x[..], &u[..])).collect();
        let cost = PendulumCost::new(PendulumCostParams::default());
        let params = Pi2Params {
            covariance_damping: 0.0,
            ..Pi2Params::default()
        };
        let new = pi2_step(&samples, &cost, &c, &params).unwrap();
        let mut s: Vec<f64> = xs
            .iter()
            .zip(&us)
            .map(|(x, u)| cost.value(x, u, 0))
            .collect();
        normalised(&mut s);
        let p = weights(&s, temperature(&s, 1.0, 1e-3));
        let f: Vec<f64> = xs.iter().zip(&us).map(|(x, u)| u[0] - x[0]).collect();
        let mean: f64 = p.iter().zip(&f).map(|(p, f)| p * f).sum();
        let var: f64 = p.iter().zip(&f).map(|(p, f)| p * (f - mean).powi(2)).sum();
        assert!((new.bias[0] - mean).abs() < 1e-12);
        assert!((new.covar[0] - var).abs() < 1e-12);
        assert!((new.chol_covar[0] - var.sqrt()).abs() < 1e-12);
        assert!((new.inv_covar[0] * var - 1.0).abs() < 1e-9);
        assert_eq!(new.gain, c.gain);
        // The cheapest sample weighs most; the mean moves towards its feedforward action.
        assert!(p[0] > p[1] && p[1] > p[2]);
        // With damping d the covariance is the old one × (var / 0.5)^(1/d).
        let damped = pi2_step(
            &samples,
            &cost,
            &c,
            &Pi2Params {
                covariance_damping: 2.0,
                ..params
            },
        )
        .unwrap();
        assert!((damped.covar[0] - 0.5 * (var / 0.5).sqrt()).abs() < 1e-12);
        // Too few samples: an error that says so.
        assert!(matches!(
            pi2_step(&samples[..1], &cost, &c, &Pi2Params::default()),
            Err(Pi2Error::Samples(_))
        ));
    }
}
