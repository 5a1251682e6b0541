//! One condition's MDGPS state, free of I/O: its local controller p_m, the dual variable η, the
//! step multiplier, and what the last C-step left for the next step adjustment (the controller
//! that drew the samples and the fit to them). Steps 2-3 and 4 of Algorithm 1 (module docs of [`super`]) are its methods;
//! the single-process loop and a driver over the worker processes hold one per condition.

use crate::codec::{CodecError, Reader, Writer, corrupt};
use crate::cost::expansion::CostExpansion;
use crate::local::controller::LinearGaussianController;
use crate::local::lqr::{ControllerRef, LqrError, forward};
use crate::model::dynamics::LinearGaussianDynamics;
use crate::shape::Shape;

use crate::local::config::IlqrConfig;
use crate::local::error::IlqrError;
use crate::local::optimizer::StepProblem;
use crate::local::rollout::{RolloutId, TaskEnv};

use crate::method::error::RunError;

/// The expected cost of `controller` under linear-Gaussian `dynamics` and the quadratic
/// `expansion`: Σ_t ½ μ_tᵀ C_t μ_t + c_tᵀ μ_t + cc_t + ½ tr(C_t Σ_t), from the forward pass's
/// marginals N(μ_t, Σ_t) (the reference's `estimate_cost`).
pub fn expected_cost(
    dynamics: &LinearGaussianDynamics,
    expansion: &CostExpansion,
    controller: &LinearGaussianController,
) -> Result<f64, LqrError> {
    let m = forward(dynamics, controller)?;
    let (t_len, n) = (expansion.shape.t, expansion.shape.n());
    let mut total = 0.0;
    for t in 0..t_len {
        total += expansion.value(t, &m.mu[t * n..(t + 1) * n]);
        let cm = &expansion.cm[t * n * n..(t + 1) * n * n];
        let sigma = &m.sigma[t * n * n..(t + 1) * n * n];
        total += 0.5 * cm.iter().zip(sigma).map(|(c, s)| c * s).sum::<f64>();
    }
    Ok(total)
}

/// The step multiplier after a C-step that predicted `predicted` and achieved `actual`
/// improvement: mult = predicted / (2 max(1e-4, predicted − actual)) clipped to [0.1, 5], times
/// the current multiplier, kept in [lo, hi].
pub fn next_step_mult(current: f64, predicted: f64, actual: f64, lo: f64, hi: f64) -> f64 {
    let mult = (predicted / (2.0 * (predicted - actual).max(1e-4))).clamp(0.1, 5.0);
    (mult * current).clamp(lo, hi)
}

/// A fit: the dynamics and cost expansion of one iteration's samples.
#[derive(Debug, Clone, PartialEq)]
struct Fit {
    dynamics: LinearGaussianDynamics,
    expansion: CostExpansion,
}

/// One condition's controller, η, step multiplier and last fits (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct ConditionState {
    controller: LinearGaussianController,
    eta: f64,
    step_mult: f64,
    /// The controller that drew the last iteration's samples, with their fit.
    previous: Option<(LinearGaussianController, Fit)>,
    /// This iteration's fit, from [`Self::fitted`] until the C-step.
    fit: Option<Fit>,
}

impl ConditionState {
    /// From the condition's starting controller, with η = `initial_eta` and multiplier 1.
    pub fn new(controller: LinearGaussianController, initial_eta: f64) -> Self {
        ConditionState {
            controller,
            eta: initial_eta,
            step_mult: 1.0,
            previous: None,
            fit: None,
        }
    }

    /// The local controller p_m: the one to sample before the C-step, the new one after it.
    pub fn controller(&self) -> &LinearGaussianController {
        &self.controller
    }

    /// The step multiplier of the coming (or last) C-step.
    pub fn step_mult(&self) -> f64 {
        self.step_mult
    }

    /// Steps 2-3: this iteration's fit to the samples of [`Self::controller`]. The step
    /// multiplier follows the improvement the last C-step predicted under the previous fit
    /// against the one this fit sees ([`next_step_mult`], kept in [lo, hi]); returns it.
    pub fn fitted(
        &mut self,
        dynamics: LinearGaussianDynamics,
        expansion: CostExpansion,
        lo: f64,
        hi: f64,
    ) -> Result<f64, LqrError> {
        if let Some((old, p)) = &self.previous {
            let before = expected_cost(&p.dynamics, &p.expansion, old)?;
            let predicted = expected_cost(&p.dynamics, &p.expansion, &self.controller)?;
            let actual = expected_cost(&dynamics, &expansion, &self.controller)?;
            self.step_mult =
                next_step_mult(self.step_mult, before - predicted, before - actual, lo, hi);
        }
        self.fit = Some(Fit {
            dynamics,
            expansion,
        });
        Ok(self.step_mult)
    }
}

impl Fit {
    fn encode(&self, w: &mut Writer) {
        self.dynamics.encode(w);
        self.expansion.encode(w);
    }

    fn decode(r: &mut Reader<'_>, shape: Shape) -> Result<Self, CodecError> {
        Ok(Fit {
            dynamics: LinearGaussianDynamics::decode(r, shape)?,
            expansion: CostExpansion::decode(r, shape)?,
        })
    }
}

impl ConditionState {
    /// The state between two iterations into a state file ([`crate::codec`]): the controller,
    /// η, the step multiplier, and a flag byte for what follows: 0 nothing, 1 the previous
    /// controller and its fit, 2 those and this iteration's fit, 3 this iteration's fit alone.
    pub fn encode(&self, w: &mut Writer) {
        self.controller.encode(w);
        w.f64(self.eta);
        w.f64(self.step_mult);
        match (&self.previous, &self.fit) {
            (None, None) => w.u8(0),
            (Some((old, fit)), now) => {
                w.u8(if now.is_some() { 2 } else { 1 });
                old.encode(w);
                fit.encode(w);
                if let Some(now) = now {
                    now.encode(w);
                }
            }
            (None, Some(now)) => {
                w.u8(3);
                now.encode(w);
            }
        }
    }

    /// The state of a condition of `shape` from [`Self::encode`]'s bytes: it continues exactly
    /// as the one written would have.
    pub fn decode(r: &mut Reader<'_>, shape: Shape) -> Result<Self, CodecError> {
        let controller = LinearGaussianController::decode(r, shape)?;
        let eta = r.f64("eta")?;
        let step_mult = r.f64("step multiplier")?;
        if !(eta.is_finite() && eta >= 0.0 && step_mult.is_finite() && step_mult > 0.0) {
            return Err(corrupt(
                "eta",
                &format!("η {eta} and the step multiplier {step_mult} must be finite, ≥ 0 and > 0"),
            ));
        }
        let (previous, fit) = match r.u8("fit flag")? {
            0 => (None, None),
            f @ (1 | 2) => {
                let old = LinearGaussianController::decode(r, shape)?;
                let fit = Fit::decode(r, shape)?;
                let now = if f == 2 {
                    Some(Fit::decode(r, shape)?)
                } else {
                    None
                };
                (Some((old, fit)), now)
            }
            3 => (None, Some(Fit::decode(r, shape)?)),
            f => return Err(corrupt("fit flag", &format!("byte {f}"))),
        };
        Ok(ConditionState {
            controller,
            eta,
            step_mult,
            previous,
            fit,
        })
    }
}

/// The system a `best-eta` C-step rates its candidates on: the condition on its environment,
/// and the ids (run seed, the condition's task, the iteration) that seed the rating rollouts.
pub struct OnSystem<'a> {
    /// The condition, its environment and its cost.
    pub task: TaskEnv<'a>,
    /// Run seed, the condition's task and the iteration.
    pub ids: RolloutId,
}

impl ConditionState {
    /// Step 4, the C-step on this iteration's fit by SMT-GPS's own LQR step
    /// ([`IlqrConfig::lqr_optimizer`], by `ilqr.step_rule`) with the KL measured against π̄_m =
    /// `reference` (the policy linearised at the condition's samples) and ε × the step
    /// multiplier: `kl-bound` minimises the expected cost subject to KL(p_m ‖ π̄_m) ≤ ε, `best-eta`
    /// takes the best of the η ladder's candidates (the expected cost − η log π̄_m), rated by
    /// rollouts on `system`. η is carried to the next C-step; the new controller replaces the
    /// current one, which is kept with the fit for the next adjustment.
    pub fn c_step<'a>(
        &mut self,
        reference: impl Into<ControllerRef<'a>>,
        ilqr: &IlqrConfig,
        system: OnSystem<'_>,
    ) -> Result<&LinearGaussianController, RunError> {
        let fit = self.fit.take().ok_or(RunError::NoFit)?;
        let OnSystem { mut task, ids } = system;
        let step = {
            let mut problem = StepProblem {
                task: task.reborrow(),
                dynamics: (&fit.dynamics).into(),
                samples: &[],
                ids,
                reference: Some(reference.into()),
                expansion: Some(&fit.expansion),
                step_mult: self.step_mult,
            };
            ilqr.lqr_optimizer()
                .step(&mut problem, &self.controller, self.eta)
                .map_err(|e| match e {
                    IlqrError::Lqr { source, .. } => RunError::Lqr(source),
                    IlqrError::Rollout { source, .. } => RunError::Rollout(source),
                    other => RunError::Options(other.to_string()),
                })?
        };
        self.eta = step.next_eta;
        let old = std::mem::replace(&mut self.controller, step.controller);
        self.previous = Some((old, fit));
        Ok(&self.controller)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cost::Cost;
    use crate::shape::Shape;
    use smtgps_sim::env::Environment;

    #[test]
    fn the_step_multiplier_follows_the_gps_rule() {
        // Achieved what was predicted: mult = p / (2 · 1e-4) clipped to 5.
        assert_eq!(next_step_mult(1.0, 2.0, 2.0, 0.5, 3.0), 3.0);
        // Achieved half: mult = 2 / (2 · 1) = 1.
        assert_eq!(next_step_mult(1.0, 2.0, 1.0, 0.5, 3.0), 1.0);
        // Got worse: mult = 1 / (2 · 3) clipped to ≥ 0.1 → 1/6, kept ≥ 0.5.
        assert_eq!(next_step_mult(1.0, 1.0, -2.0, 0.5, 3.0), 0.5);
        assert!((next_step_mult(2.0, 1.0, -2.0, 0.1, 3.0) - 2.0 / 6.0).abs() < 1e-12);
    }

    /// x' = x + u from x0 = 1 exactly, cost ½ x² + ½ u² per step, over 4 steps.
    fn scalar_problem() -> (LinearGaussianDynamics, CostExpansion) {
        let shape = Shape::new(4, 1, 1);
        let mut dynamics = LinearGaussianDynamics::zeros(shape);
        for t in 0..4 {
            dynamics.fm[t * 2] = 1.0;
            dynamics.fm[t * 2 + 1] = 1.0;
        }
        dynamics.x0mu[0] = 1.0;
        let mut expansion = CostExpansion::zeros(shape);
        for t in 0..4 {
            expansion.cm[t * 4] = 1.0;
            expansion.cm[t * 4 + 3] = 1.0;
        }
        (dynamics, expansion)
    }

    #[test]
    fn expected_cost_of_a_deterministic_scalar_system_matches_its_rollout() {
        // u = −0.5 x: x_t = 0.5^t.
        let (dynamics, expansion) = scalar_problem();
        let mut controller = LinearGaussianController::zero(dynamics.shape, 1e-12);
        controller.gain.iter_mut().for_each(|k| *k = -0.5);
        let got = expected_cost(&dynamics, &expansion, &controller).unwrap();
        let want: f64 = (0..4).map(|t| 0.5f64.powi(2 * t) * (0.5 + 0.125)).sum();
        // The 1e-12 action variance adds ½ · 1e-12 per step and its propagation.
        assert!((got - want).abs() < 1e-9, "{got} vs {want}");
    }

    #[test]
    fn the_eta_ladder_takes_the_best_rated_rung_and_keeps_the_controller_when_none_is_better() {
        use crate::local::lqr::LqrOptions;
        use crate::local::optimizer::EtaLadder;
        let (dynamics, expansion) = scalar_problem();
        let start = LinearGaussianController::zero(dynamics.shape, 1.0);
        let rate = |c: &LinearGaussianController| expected_cost(&dynamics, &expansion, c);
        let options = LqrOptions::default();
        let ladder = EtaLadder {
            dynamics: (&dynamics).into(),
            expansion: &expansion,
            reference: (&start).into(),
            options: &options,
        };
        // Rated by the exact model: the smallest η (nearest the unconstrained LQR) wins.
        let etas = [1e-6, 1e-2, 1.0, 1e2];
        let (eta, new) = ladder
            .best(&start, etas, rate)
            .unwrap()
            .expect("a better rung");
        let (before, after) = (rate(&start).unwrap(), rate(&new).unwrap());
        assert!(after < before, "{after} vs {before}");
        let at = |eta: f64| {
            let b = crate::local::lqr::backward(&dynamics, &expansion, &start, eta, &options);
            let mut c = start.clone();
            c.gain.copy_from_slice(&b.as_ref().unwrap().controller.gain);
            c.bias.copy_from_slice(&b.unwrap().controller.bias);
            rate(&c).unwrap()
        };
        assert!(etas.iter().all(|&e| after <= at(e)), "not the best rung");
        assert_eq!(after, at(eta), "the η returned is the rung taken");
        // K and k move, C stays the current one.
        assert_eq!(new.covar, start.covar);
        // A rating that finds every candidate worse keeps the controller.
        let mut calls = 0;
        let worse = |_: &LinearGaussianController| {
            calls += 1;
            Ok::<_, LqrError>(if calls == 1 { 0.0 } else { 1.0 })
        };
        assert!(ladder.best(&start, etas, worse).unwrap().is_none());
    }

    /// The `kl-bound` step with ε = kl_step · T = 1, and the system it is given (a pendulum,
    /// never stepped: the step rolls nothing out) with its cost and rollout ids.
    fn kl_bound_step() -> (
        IlqrConfig,
        smtgps_sim::pendulum::Pendulum,
        crate::cost::PendulumCost,
        RolloutId,
    ) {
        let ilqr = IlqrConfig {
            kl_step: 0.25,
            ..IlqrConfig::default()
        };
        let env = smtgps_sim::pendulum::Pendulum::new(Default::default()).unwrap();
        let cost = crate::cost::PendulumCost::new(Default::default());
        let ids = RolloutId {
            run_seed: 1,
            task: 0,
            iteration: 0,
            sample: 0,
        };
        (ilqr, env, cost, ids)
    }

    #[test]
    fn a_c_step_needs_its_fit_lowers_the_expected_cost_and_adapts_the_next_step() {
        let (dynamics, expansion) = scalar_problem();
        let start = LinearGaussianController::zero(dynamics.shape, 1.0);
        let (ilqr, mut env, cost, ids) = kl_bound_step();
        fn system<'a>(
            env: &'a mut dyn Environment,
            cost: &'a dyn Cost,
            ids: RolloutId,
        ) -> OnSystem<'a> {
            OnSystem {
                task: TaskEnv {
                    env,
                    condition: &[0.0, 0.0],
                    cost,
                },
                ids,
            }
        }
        let mut state = ConditionState::new(start.clone(), 1.0);
        assert!(
            state
                .c_step(&start, &ilqr, system(&mut env, &cost, ids))
                .is_err(),
            "no fit yet"
        );
        // The first fit has nothing to compare with: the multiplier stays 1.
        let first = state.fitted(dynamics.clone(), expansion.clone(), 0.5, 3.0);
        assert_eq!(first.unwrap(), 1.0);
        let before = expected_cost(&dynamics, &expansion, &start).unwrap();
        let new = state
            .c_step(&start, &ilqr, system(&mut env, &cost, ids))
            .unwrap()
            .clone();
        let after = expected_cost(&dynamics, &expansion, &new).unwrap();
        assert!(after < before, "{after} vs {before}");
        assert_eq!(state.controller(), &new);
        // The same exact model again: achieved = predicted, so the multiplier grows to its cap.
        let mult = state.fitted(dynamics, expansion, 0.5, 3.0).unwrap();
        assert_eq!(mult, 3.0);
        assert_eq!(state.step_mult(), 3.0);
    }

    /// A state read back from its bytes is the state written, at each point between steps, and
    /// the next fit and C-step from it give the same controller, η and multiplier bit for bit.
    #[test]
    fn a_state_read_back_continues_exactly_and_a_cut_one_is_refused() {
        let (dynamics, expansion) = scalar_problem();
        let shape = dynamics.shape;
        let start = LinearGaussianController::zero(shape, 1.0);
        let (ilqr, mut env, cost, ids) = kl_bound_step();
        let round_trip = |s: &ConditionState| {
            let mut w = Writer::default();
            s.encode(&mut w);
            let bytes = w.into_bytes();
            let mut r = Reader::new(&bytes, 0, "the test");
            let back = ConditionState::decode(&mut r, shape).unwrap();
            r.finish().unwrap();
            (back, bytes)
        };
        let mut state = ConditionState::new(start.clone(), 1.0);
        assert_eq!(round_trip(&state).0, state);
        let mut step = |s: &mut ConditionState, scale: f64| {
            let mut e = expansion.clone();
            e.cm.iter_mut().for_each(|c| *c *= scale);
            s.fitted(dynamics.clone(), e, 0.5, 3.0).unwrap();
            assert_eq!(round_trip(s).0, *s, "with this iteration's fit");
            let system = OnSystem {
                task: TaskEnv {
                    env: &mut env,
                    condition: &[0.0, 0.0],
                    cost: &cost,
                },
                ids,
            };
            s.c_step(&start, &ilqr, system).unwrap();
        };
        step(&mut state, 1.0);
        let (mut back, bytes) = round_trip(&state);
        assert_eq!(back, state, "with the previous controller and its fit");
        step(&mut state, 2.0);
        step(&mut back, 2.0);
        assert_eq!(back, state);
        assert_eq!(back.eta.to_bits(), state.eta.to_bits());
        // Cut anywhere: an error naming a field, never a panic or a state.
        for cut in [0, 1, bytes.len() / 2, bytes.len() - 1] {
            let mut r = Reader::new(&bytes[..cut], 0, "the test");
            assert!(
                ConditionState::decode(&mut r, shape).is_err(),
                "cut at {cut}"
            );
        }
        // Another shape's state is refused.
        let mut r = Reader::new(&bytes, 0, "the test");
        let e = ConditionState::decode(&mut r, Shape::new(5, 1, 1)).unwrap_err();
        assert!(e.to_string().contains("controller gain"), "{e}");
    }
}
