//! The pendulum cost of eq. 18: ½ w_u u² + ½ w_x (θ − 0)² + ½ w_v (θ̇ − 0)², the state terms
//! multiplied by `final_multiplier` at the last step (the paper's missing square on the velocity
//! term is a typo). θ is the state's unwrapped angle, so the cost is smooth everywhere.

use serde::Deserialize;

use super::{Cost, CostDerivatives};
use smtgps_sim::params::{ParamError, non_negative, positive};

/// Weights of eq. 18.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PendulumCostParams {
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
            w_u: 1e-3,
            w_x: 1.0,
            w_v: 0.1,
            final_multiplier: 1000.0,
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
        0.5 * p.w_u * u[0] * u[0] + 0.5 * m * (p.w_x * x[0] * x[0] + p.w_v * x[1] * x[1])
    }

    fn derivatives(&self, x: &[f64], u: &[f64], final_step: bool, out: &mut CostDerivatives) {
        let p = &self.params;
        let m = self.state_scale(final_step);
        out.clear();
        out.l = self.value(x, u, final_step);
        out.lx[0] = m * p.w_x * x[0];
        out.lx[1] = m * p.w_v * x[1];
        out.lu[0] = p.w_u * u[0];
        out.lxx[0] = m * p.w_x;
        out.lxx[3] = m * p.w_v;
        out.luu[0] = p.w_u;
    }
}
