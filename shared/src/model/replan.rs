//! DAgger labels from re-planning on the learned model (docs/design.md §4, "labels from a
//! re-plan").
//!
//! The time-indexed teacher u = ū_t + K_t (x − x̄_t) is a good label only near its own path
//! x̄_t. A policy that falls behind or ahead of that path visits states the teacher passed at
//! another time, and the clock's label there can point the other way (on the pendulum's π
//! start the same state near the bottom gets +2 and −2 from different steps). Here a visited
//! state is labelled by the plan that starts from it instead: every `every` steps t = a of a
//! visited trajectory, the box-constrained iLQR on the model runs from x_a over the remaining
//! T − a steps (the cost's own to-go indexing), from three starts: the actions the trajectory
//! took from a on, the guide's (the teacher's) actions from a on, and the previous anchor's
//! plan shifted by `every`. The states t ∈ [a, a + every) are labelled with that plan's LQR
//! feedback, u = ū'_{t−a} + K'_{t−a} (x_t − x̄'_{t−a}), clipped to the actuator's limits.
//! No environment step is taken: the model is fitted to transitions already counted.

// Row-major matrix arithmetic by index reads as the maths it writes out.
#![allow(clippy::needless_range_loop)]

use crate::cost::{Cost, CostDerivatives};
use crate::model::plan::{IlqrSettings, Plan, ilqr_from_starts, lqr_gains};
use crate::model::rff::RffModel;

/// The re-planning's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReplanSettings {
    /// Steps between two re-plans along a visited trajectory (1: every state).
    pub every: usize,
    /// The iLQR of each re-plan.
    pub ilqr: IlqrSettings,
    /// w of the coaching term ½ w ‖u_t − u^π_t‖² added to every re-plan's cost, which keeps
    /// the labels near the learner's own actions u^π_t along the trajectory (0: none).
    pub coach: f64,
}

/// `inner` plus ½ w ‖u − r_t‖², with r_t the reference action of step t = T − 1 − to_go.
struct Coached<'a> {
    inner: &'a dyn Cost,
    reference: &'a [f64],
    weight: f64,
    t_len: usize,
}

impl Coached<'_> {
    fn r(&self, to_go: usize) -> &[f64] {
        let du = self.inner.dims().1;
        let t = self.t_len - 1 - to_go.min(self.t_len - 1);
        &self.reference[t * du..(t + 1) * du]
    }
}

impl Cost for Coached<'_> {
    fn dims(&self) -> (usize, usize) {
        self.inner.dims()
    }

    fn value(&self, x: &[f64], u: &[f64], to_go: usize) -> f64 {
        let r = self.r(to_go);
        let pull: f64 = u.iter().zip(r).map(|(a, b)| (a - b) * (a - b)).sum();
        self.inner.value(x, u, to_go) + 0.5 * self.weight * pull
    }

    fn derivatives(&self, x: &[f64], u: &[f64], to_go: usize, out: &mut CostDerivatives) {
        self.inner.derivatives(x, u, to_go, out);
        let du = u.len();
        let r = self.r(to_go);
        for i in 0..du {
            let e = u[i] - r[i];
            out.l += 0.5 * self.weight * e * e;
            out.lu[i] += self.weight * e;
            out.luu[i * du + i] += self.weight;
        }
    }
}

/// The labels (T × dU) of one visited trajectory: states `xs` (T × dX), the actions it took
/// `us` (T × dU), the learner's mean actions there `mean` (T × dU, the coaching term's
/// reference), the guide's actions `guide` (T × dU); plans within `plan_limits`, labels
/// clipped to `limits` (module docs).
#[allow(clippy::too_many_arguments)]
pub fn replan_labels(
    model: &RffModel,
    cost: &dyn Cost,
    xs: &[f64],
    us: &[f64],
    mean: &[f64],
    guide: &[f64],
    plan_limits: &[f64],
    limits: &[f64],
    settings: &ReplanSettings,
) -> Vec<f64> {
    let (dx, du) = model.dims();
    let t_len = us.len() / du.max(1);
    let coached = Coached {
        inner: cost,
        reference: mean,
        weight: settings.coach,
        t_len,
    };
    let cost: &dyn Cost = if settings.coach > 0.0 { &coached } else { cost };
    let every = settings.every.max(1);
    let mut labels = vec![0.0; t_len * du];
    let mut previous: Option<Plan> = None;
    for a in (0..t_len).step_by(every) {
        let h = t_len - a;
        let mut starts = vec![us[a * du..].to_vec(), guide[a * du..].to_vec()];
        if let Some(p) = &previous {
            let shift = a - (t_len - p.us.len() / du);
            starts.push(p.us[shift * du..].to_vec());
        }
        let plan = ilqr_from_starts(
            model,
            cost,
            &xs[a * dx..(a + 1) * dx],
            &starts,
            plan_limits,
            &settings.ilqr,
        );
        let gain = lqr_gains(model, cost, &plan).unwrap_or_else(|| vec![0.0; h * du * dx]);
        for t in a..(a + every).min(t_len) {
            let s = t - a;
            for i in 0..du {
                let mut v = plan.us[s * du + i];
                for j in 0..dx {
                    v += gain[s * du * dx + i * dx + j] * (xs[t * dx + j] - plan.xs[s * dx + j]);
                }
                let l = limits.get(i).copied().unwrap_or(f64::INFINITY);
                labels[t * du + i] = v.clamp(-l, l);
            }
        }
        previous = Some(plan);
    }
    labels
}
