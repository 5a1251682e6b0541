//! The pendulum cost of eq. 18: ½ w_u u² + ½ w_x a(θ)² + ½ w_v θ̇², the state terms multiplied by
//! `final_multiplier` at the last step (the paper's missing square on the velocity term is a
//! typo). The angle term a(θ) is chosen by [`AngleTerm`]: the unwrapped θ (smooth, but going up
//! the far side costs more than half a turn), gymnasium's wrapped θ ∈ [−π, π) (periodic, with a
//! kink at the bottom), or the chord 2 sin(θ/2) (periodic and smooth: ½ a² = 1 − cos θ), whose
//! second derivative is taken in the Gauss-Newton form w_x a′² = w_x cos²(θ/2) ≥ 0 so that the
//! LQR's cost Hessian stays positive semi-definite (DESIGN.md §5).

use serde::Deserialize;

use super::{Cost, CostDerivatives};
use smtgps_sim::params::{ParamError, non_negative, positive};

/// The angle term a(θ) of the pendulum cost; θ = 0 is upright.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum AngleTerm {
    /// a = θ, the state's unwrapped angle (eq. 18 read literally).
    Unwrapped,
    /// a = wrap(θ) ∈ [−π, π), gymnasium's Pendulum-v1 reward.
    Wrapped,
    /// a = 2 sin(θ/2): ½ a² = 1 − cos θ, periodic and smooth; ≈ θ near upright.
    Chord,
}

/// wrap(θ) ∈ [−π, π).
pub fn wrap_angle(theta: f64) -> f64 {
    (theta + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI) - std::f64::consts::PI
}

impl AngleTerm {
    /// (a(θ), a′(θ)).
    fn residual(self, theta: f64) -> (f64, f64) {
        match self {
            Self::Unwrapped => (theta, 1.0),
            Self::Wrapped => (wrap_angle(theta), 1.0),
            Self::Chord => (2.0 * (0.5 * theta).sin(), (0.5 * theta).cos()),
        }
    }
}

/// Gymnasium's Pendulum-v1 cost of one episode: Σ wrap(θ)² + 0.1 θ̇² + 0.001 u², u clipped to
/// ±`max_torque` (no ½; the negated per-episode reward gymnasium users quote). `xs` is (T × 2),
/// `us` (T × 1), row-major; every step's state and action count.
pub fn gymnasium_cost(xs: &[f64], us: &[f64], max_torque: f64) -> f64 {
    xs.chunks_exact(2)
        .zip(us)
        .map(|(x, &u)| {
            let th = wrap_angle(x[0]);
            let u = u.clamp(-max_torque, max_torque);
            th * th + 0.1 * x[1] * x[1] + 0.001 * u * u
        })
        .sum()
}

/// Weights of eq. 18.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PendulumCostParams {
    /// The angle term a(θ).
    pub angle: AngleTerm,
    /// w_u, on the torque.
    pub w_u: f64,
    /// w_x, on the angle.
    pub w_x: f64,
    /// w_v, on the angular velocity.
    pub w_v: f64,
    /// Multiplier of the state terms at the final step.
    pub final_multiplier: f64,
}

impl Default for PendulumCostParams {
    fn default() -> Self {
        Self {
            angle: AngleTerm::Wrapped,
            w_u: 1e-3,
            w_x: 1.0,
            w_v: 0.1,
            final_multiplier: 1.0,
        }
    }
}

impl PendulumCostParams {
    /// Checks every value's range; the error names the key.
    pub fn validate(&self) -> Result<(), ParamError> {
        positive("w_u", self.w_u)?;
        non_negative("w_x", self.w_x)?;
        non_negative("w_v", self.w_v)?;
        positive("final_multiplier", self.final_multiplier)
    }
}

/// The cost of eq. 18.
#[derive(Debug, Clone, PartialEq)]
pub struct PendulumCost {
    /// Its weights.
    pub params: PendulumCostParams,
}

impl PendulumCost {
    /// A cost with the given weights.
    pub fn new(params: PendulumCostParams) -> Self {
        Self { params }
    }

    fn state_scale(&self, final_step: bool) -> f64 {
        if final_step {
            self.params.final_multiplier
        } else {
            1.0
        }
    }
}

impl Cost for PendulumCost {
    fn dims(&self) -> (usize, usize) {
        (2, 1)
    }

    fn value(&self, x: &[f64], u: &[f64], final_step: bool) -> f64 {
        let p = &self.params;
        let m = self.state_scale(final_step);
        let (a, _) = p.angle.residual(x[0]);
        0.5 * p.w_u * u[0] * u[0] + 0.5 * m * (p.w_x * a * a + p.w_v * x[1] * x[1])
    }

    fn derivatives(&self, x: &[f64], u: &[f64], final_step: bool, out: &mut CostDerivatives) {
        let p = &self.params;
        let m = self.state_scale(final_step);
        out.clear();
        out.l = self.value(x, u, final_step);
        let (a, da) = p.angle.residual(x[0]);
        out.lx[0] = m * p.w_x * a * da;
        out.lx[1] = m * p.w_v * x[1];
        out.lu[0] = p.w_u * u[0];
        // Gauss-Newton: w_x a′² (exact for the unwrapped and wrapped terms, a′ = 1).
        out.lxx[0] = m * p.w_x * da * da;
        out.lxx[3] = m * p.w_v;
        out.luu[0] = p.w_u;
    }
}
