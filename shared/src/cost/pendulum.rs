//! The pendulum cost of eq. 18: ½ w_u u² + ½ w_x a(θ)² + ½ w_v θ̇², the state terms multiplied by
//! `final_multiplier` at the last `hold_window` steps (1: the last only) (the paper's missing square on the velocity term is a
//! typo). The angle term a(θ) is chosen by [`AngleTerm`]: the unwrapped θ (smooth, but going up
//! the far side costs more than half a turn), gymnasium's wrapped θ ∈ [−π, π) (periodic, with a
//! kink at the bottom), or the chord 2 sin(θ/2) (periodic and smooth: ½ a² = 1 − cos θ), whose
//! second derivative is taken in the Gauss-Newton form w_x a′² = w_x cos²(θ/2) ≥ 0 so that the
//! LQR's cost Hessian stays positive semi-definite (docs/design.md §5).
//!
//! Over the hold window an optional precision term `hold_l1` · √(α + a²) is added (the
//! √-part of the GPS reference's ℓ12 penalty, eq. 19's ℓ12 applied to the angle): the quadratic
//! term is flat at upright, so a controller that ends 0.01 rad off pays almost nothing for it;
//! the √-term's slope is about `hold_l1` from a few √α away on, and asks for precision.

use serde::{Deserialize, Serialize};

use super::{Cost, CostDerivatives};
use smtgps_sim::params::{ParamError, non_negative, positive};

/// The angle term a(θ) of the pendulum cost; θ = 0 is upright.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum AngleTerm {
    /// a = θ, the state's unwrapped angle (eq. 18 read literally).
    Unwrapped,
    /// a = wrap(θ) ∈ [−π, π), gymnasium's Pendulum-v1 reward.
    Wrapped,
    /// a = 2 sin(θ/2): ½ a² = 1 − cos θ, periodic and smooth; ≈ θ near upright.
    Chord,
}

pub use smtgps_sim::pendulum::{gymnasium_cost, wrap_angle};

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

/// Weights of eq. 18.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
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
    /// H: the multiplier applies at the last H states x_{T−H+1} … x_T (1: the last only,
    /// eq. 18), a window in which the pendulum must already hold upright.
    pub hold_window: usize,
    /// l1 of the precision term l1 √(α + a²) at each of the hold window's states (0: none).
    pub hold_l1: f64,
    /// α of that term: it is smooth within about √α of upright.
    pub l1_alpha: f64,
    /// w_lim of a penalty ½ w_lim (|u| − u_max)₊² on the commanded torque beyond the actuator
    /// limit u_max (`env.max_torque`; 0: none, the paper's eq. 18). The environment clips the
    /// torque, so beyond the limit the command has no effect, the fitted dynamics see none,
    /// and without this term the LQR's commands drift to tens of N·m in the hold window: the
    /// local controller then acts bang-bang through the clip, and its labels u* = K x + k,
    /// clipped, carry no feedback for the policy to learn (docs/notebook.md, ninth round).
    pub w_limit: f64,
}

impl Default for PendulumCostParams {
    fn default() -> Self {
        Self {
            angle: AngleTerm::Wrapped,
            w_u: 1e-3,
            w_x: 1.0,
            w_v: 0.1,
            final_multiplier: 1.0,
            hold_window: 1,
            hold_l1: 0.0,
            l1_alpha: 1e-5,
            w_limit: 0.0,
        }
    }
}

impl PendulumCostParams {
    /// Checks every value's range; the error names the key.
    pub fn validate(&self) -> Result<(), ParamError> {
        positive("w_u", self.w_u)?;
        non_negative("w_x", self.w_x)?;
        non_negative("w_v", self.w_v)?;
        positive("final_multiplier", self.final_multiplier)?;
        non_negative("hold_l1", self.hold_l1)?;
        positive("l1_alpha", self.l1_alpha)?;
        non_negative("w_limit", self.w_limit)?;
        if self.hold_window == 0 {
            return Err(ParamError::new(
                "hold_window",
                0,
                "must be >= 1 (1: the multiplier at the last step only)",
            ));
        }
        Ok(())
    }
}

/// The cost of eq. 18.
#[derive(Debug, Clone, PartialEq)]
pub struct PendulumCost {
    /// Its weights.
    pub params: PendulumCostParams,
    /// u_max of the over-limit penalty (∞: none).
    pub limit: f64,
}

impl PendulumCost {
    /// A cost with the given weights and no actuator limit.
    pub fn new(params: PendulumCostParams) -> Self {
        Self {
            params,
            limit: f64::INFINITY,
        }
    }

    /// The same with the actuator limit u_max of the `w_limit` penalty.
    pub fn with_limit(self, limit: f64) -> Self {
        Self { limit, ..self }
    }

    /// (|u| − u_max)₊ · sign(u): the command's excess over the limit, signed.
    fn excess(&self, u: f64) -> f64 {
        let over = (u.abs() - self.limit).max(0.0);
        over.copysign(u)
    }

    /// The state terms' multiplier at a step with `to_go` steps after it.
    fn state_scale(&self, to_go: usize) -> f64 {
        if to_go < self.params.hold_window {
            self.params.final_multiplier
        } else {
            1.0
        }
    }

    /// The precision term's l1 at a step with `to_go` steps after it.
    fn precision_l1(&self, to_go: usize) -> f64 {
        if to_go < self.params.hold_window {
            self.params.hold_l1
        } else {
            0.0
        }
    }
}

impl Cost for PendulumCost {
    fn dims(&self) -> (usize, usize) {
        (2, 1)
    }

    fn value(&self, x: &[f64], u: &[f64], to_go: usize) -> f64 {
        let p = &self.params;
        let m = self.state_scale(to_go);
        let (a, _) = p.angle.residual(x[0]);
        let mut v = 0.5 * p.w_u * u[0] * u[0] + 0.5 * m * (p.w_x * a * a + p.w_v * x[1] * x[1]);
        let l1 = self.precision_l1(to_go);
        if l1 > 0.0 {
            v += l1 * (p.l1_alpha + a * a).sqrt();
        }
        if p.w_limit > 0.0 {
            let e = self.excess(u[0]);
            v += 0.5 * p.w_limit * e * e;
        }
        v
    }

    fn derivatives(&self, x: &[f64], u: &[f64], to_go: usize, out: &mut CostDerivatives) {
        let p = &self.params;
        let m = self.state_scale(to_go);
        out.clear();
        out.l = self.value(x, u, to_go);
        let (a, da) = p.angle.residual(x[0]);
        out.lx[0] = m * p.w_x * a * da;
        out.lx[1] = m * p.w_v * x[1];
        out.lu[0] = p.w_u * u[0];
        // Gauss-Newton: w_x a′² (exact for the unwrapped and wrapped terms, a′ = 1).
        out.lxx[0] = m * p.w_x * da * da;
        out.lxx[3] = m * p.w_v;
        out.luu[0] = p.w_u;
        if p.w_limit > 0.0 {
            let e = self.excess(u[0]);
            out.lu[0] += p.w_limit * e;
            if e != 0.0 {
                out.luu[0] += p.w_limit;
            }
        }
        let l1 = self.precision_l1(to_go);
        if l1 > 0.0 {
            // d/dθ l1 √(α + a²) = l1 a a′ / r; its second derivative l1 α a′² / r³ ≥ 0 (the
            // a″ part left out, as in the quadratic term's Gauss-Newton form).
            let r = (p.l1_alpha + a * a).sqrt();
            out.lx[0] += l1 * a * da / r;
            out.lxx[0] += l1 * p.l1_alpha * da * da / (r * r * r);
        }
    }
}
