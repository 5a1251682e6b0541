//! The peg-insertion cost of eq. 19: ½ Σ_j w_u,j u_j² + ℓ12(p(q) − p*) at every step, and at the
//! last step (the last `hold_window` steps) a further final-only ℓ12 term (the GPS peg example's two forward-kinematics costs).
//!
//! ℓ12(z) = ½ l2 Σ_i w_p,i z_i² + l1 √(α + Σ_i w_p,i z_i²) over the six coordinates of the two
//! end-effector points. p(q) comes from the arm's analytic forward kinematics, so the derivatives
//! in x sit on the joint angles q: ℓ_q = Jᵀ ℓ_p and ℓ_qq = Jᵀ ℓ_pp J + Σ_i ℓ_p,i ∂²p_i/∂q², with the
//! Jacobian J and Hessian of the kinematics (exact, not Gauss-Newton).

use serde::{Deserialize, Serialize};

use super::{Cost, CostDerivatives};
use smtgps_sim::params::{ParamError, non_negative, positive};
use smtgps_sim::peg::PegParams;
use smtgps_sim::peg::kinematics::{EePoints, ee_points};

const NQ: usize = 7;
const DX: usize = 26;

/// Weights of eq. 19 ([GPS] peg example values by default).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PegCostParams {
    /// Scale of the action cost: w_u,j = action_weight / action_gains[j].
    pub action_weight: f64,
    /// Per-joint gains dividing the action weight (the PR2 gains of [GPS]).
    pub action_gains: [f64; NQ],
    /// w_p: per-coordinate weights of the six point coordinates.
    pub point_weights: [f64; 6],
    /// l1 of the every-step ℓ12 term.
    pub l1: f64,
    /// l2 of the every-step ℓ12 term.
    pub l2: f64,
    /// α inside the square root (smooths the ℓ1 kink).
    pub alpha: f64,
    /// l1 of the final-only term.
    pub final_l1: f64,
    /// l2 of the final-only term.
    pub final_l2: f64,
    /// Multiplier of the final-only term.
    pub final_multiplier: f64,
    /// H: the final-only term applies at the last H states (1: x_T only, eq. 19 and the GPS
    /// peg example), so that a local controller that arrives early is rewarded for staying.
    pub hold_window: usize,
}

impl Default for PegCostParams {
    fn default() -> Self {
        Self {
            action_weight: 1e-3,
            action_gains: [3.09, 1.08, 0.393, 0.674, 0.111, 0.152, 0.098],
            point_weights: [2.0, 2.0, 1.0, 2.0, 2.0, 1.0],
            l1: 0.1,
            l2: 10.0,
            alpha: 1e-5,
            final_l1: 1.0,
            final_l2: 0.0,
            final_multiplier: 10.0,
            hold_window: 1,
        }
    }
}

impl PegCostParams {
    /// Checks every value's range; the error names the key.
    pub fn validate(&self) -> Result<(), ParamError> {
        positive("action_weight", self.action_weight)?;
        for (i, g) in self.action_gains.iter().enumerate() {
            positive(&format!("action_gains[{i}]"), *g)?;
        }
        for (i, w) in self.point_weights.iter().enumerate() {
            non_negative(&format!("point_weights[{i}]"), *w)?;
        }
        non_negative("l1", self.l1)?;
        non_negative("l2", self.l2)?;
        positive("alpha", self.alpha)?;
        non_negative("final_l1", self.final_l1)?;
        non_negative("final_l2", self.final_l2)?;
        non_negative("final_multiplier", self.final_multiplier)?;
        if self.hold_window == 0 {
            return Err(ParamError::new(
                "hold_window",
                0,
                "must be >= 1 (1: the final-only term at the last step only)",
            ));
        }
        Ok(())
    }

    /// w_u per joint.
    pub fn action_weights(&self) -> [f64; NQ] {
        let mut w = [0.0; NQ];
        for (wi, g) in w.iter_mut().zip(&self.action_gains) {
            *wi = self.action_weight / g;
        }
        w
    }
}

/// The cost of eq. 19 for one condition (base offset) of the arm.
#[derive(Debug, Clone)]
pub struct PegCost {
    params: PegCostParams,
    env: PegParams,
    base: [f64; 2],
    wu: [f64; NQ],
    target: [f64; 6],
}

/// ℓ12 of a weighted 6-vector and its gradient and Hessian in z.
struct L12 {
    value: f64,
    grad: [f64; 6],
    hess: [[f64; 6]; 6],
}

fn l12(z: &[f64; 6], w: &[f64; 6], l1: f64, l2: f64, alpha: f64) -> L12 {
    let s: f64 = (0..6).map(|i| w[i] * z[i] * z[i]).sum();
    let r = (alpha + s).sqrt();
    let mut grad = [0.0; 6];
    let mut hess = [[0.0; 6]; 6];
    for i in 0..6 {
        let wz_i = w[i] * z[i];
        grad[i] = l2 * wz_i + l1 * wz_i / r;
        hess[i][i] = l2 * w[i] + l1 * w[i] / r;
        for j in 0..6 {
            hess[i][j] -= l1 * wz_i * w[j] * z[j] / (r * r * r);
        }
    }
    L12 {
        value: 0.5 * l2 * s + l1 * r,
        grad,
        hess,
    }
}

impl PegCost {
    /// The cost for the arm with parameters `env` (kinematics and targets) at base offset `base`.
    pub fn new(params: PegCostParams, env: PegParams, base: [f64; 2]) -> Self {
        let wu = params.action_weights();
        let mut target = [0.0; 6];
        for (k, t) in env.targets.iter().enumerate() {
            target[3 * k..3 * k + 3].copy_from_slice(t);
        }
        Self {
            params,
            env,
            base,
            wu,
            target,
        }
    }

    fn joint_angles(x: &[f64]) -> [f64; NQ] {
        let mut q = [0.0; NQ];
        q.copy_from_slice(&x[..NQ]);
        q
    }

    /// The ℓ12 terms of a step as (multiplier, l1, l2): the every-step term, and at the last
    /// step the final-only term.
    fn terms(&self, final_step: bool) -> impl Iterator<Item = (f64, f64, f64)> {
        let p = &self.params;
        let every = (1.0, p.l1, p.l2);
        let last = (p.final_multiplier, p.final_l1, p.final_l2);
        std::iter::once(every).chain(final_step.then_some(last))
    }

    /// The kinematics at the state's joint angles and the points' offset z = p(q) − p*.
    fn offset(&self, x: &[f64]) -> (EePoints, [f64; 6]) {
        let kin = ee_points(&self.env, self.base, &Self::joint_angles(x));
        let mut z = kin.points;
        for (zi, ti) in z.iter_mut().zip(&self.target) {
            *zi -= ti;
        }
        (kin, z)
    }

    fn action_cost(&self, u: &[f64]) -> f64 {
        self.wu.iter().zip(u).map(|(w, ui)| 0.5 * w * ui * ui).sum()
    }
}

impl Cost for PegCost {
    fn dims(&self) -> (usize, usize) {
        (DX, NQ)
    }

    fn value(&self, x: &[f64], u: &[f64], to_go: usize) -> f64 {
        let (_, z) = self.offset(x);
        let w = &self.params.point_weights;
        let state: f64 = self
            .terms(to_go < self.params.hold_window)
            .map(|(m, l1, l2)| m * l12(&z, w, l1, l2, self.params.alpha).value)
            .sum();
        self.action_cost(u) + state
    }

    // Index loops mirror the formulas ℓ_q = Jᵀ ℓ_p, ℓ_qq = Jᵀ ℓ_pp J + Σ ℓ_p,i H_i.
    #[allow(clippy::needless_range_loop)]
    fn derivatives(&self, x: &[f64], u: &[f64], to_go: usize, out: &mut CostDerivatives) {
        out.clear();
        let (kin, z) = self.offset(x);
        // Derivatives of the point terms in p, summed over the every-step and final terms.
        let mut lp = [0.0; 6];
        let mut lpp = [[0.0; 6]; 6];
        let mut l = 0.0;
        for (m, l1, l2) in self.terms(to_go < self.params.hold_window) {
            let t = l12(&z, &self.params.point_weights, l1, l2, self.params.alpha);
            l += m * t.value;
            for i in 0..6 {
                lp[i] += m * t.grad[i];
                for j in 0..6 {
                    lpp[i][j] += m * t.hess[i][j];
                }
            }
        }
        let jac = &kin.jac;
        for a in 0..NQ {
            out.lx[a] = (0..6).map(|i| jac[i][a] * lp[i]).sum();
            for b in 0..NQ {
                let mut h = 0.0;
                for i in 0..6 {
                    h += lp[i] * kin.hess[i][a][b];
                    for j in 0..6 {
                        h += jac[i][a] * lpp[i][j] * jac[j][b];
                    }
                }
                out.lxx[a * DX + b] = h;
            }
        }
        for (j, (w, uj)) in self.wu.iter().zip(u).enumerate() {
            out.lu[j] = w * uj;
            out.luu[j * NQ + j] = *w;
        }
        out.l = l + self.action_cost(u);
    }
}

/// ℓ12's value, for tests elsewhere in the crate.
#[cfg(test)]
pub(crate) fn l12_for_test(z: &[f64; 6], w: &[f64; 6], l1: f64, l2: f64, alpha: f64) -> f64 {
    l12(z, w, l1, l2, alpha).value
}
