//! The C-step's optimisers (line 7 of Algorithm 2), one [`LocalOptimizer`] each: the next
//! local controller u_t ~ N(K_t x_t + k_t, C_t) from one iteration's samples and the dynamics
//! fitted to them.
//!
//! - [`KlBoundLqr`]: GPS's dual search on the dual variable η for the LQR controller with
//!   KL(p_new ‖ p_prev) = ε (`step_rule = "kl-bound"`).
//! - [`BestEtaLqr`]: one LQR backward pass per η of a ladder, the candidates scored by rollouts
//!   on the system itself (`step_rule = "best-eta"`).
//! - [`Pi2Step`]: PI² on the samples' costs-to-go, no model (`optimizer = "pi2"`).
//! - [`Pi2ThenLqr`]: the PI² step while no sample succeeds, an LQR step once one does
//!   (`optimizer = "pi2-lqr"`).
//!
//! [`IlqrConfig::local_optimizer`] builds the configured one; [`crate::local::ilqr::c_step`] takes one
//! step with it. A new optimiser is one implementation here and one `[ilqr] optimizer` value.

use std::borrow::Cow;

use crate::cost::expansion::CostExpansion;
use crate::local::config::{IlqrConfig, kl_bound};
use crate::local::controller::LinearGaussianController;
use crate::local::error::IlqrError;
use crate::local::lqr::{ControllerRef, DynamicsRef, LqrError, LqrOptions, backward, update};
use crate::local::pi2::{Pi2Error, Pi2Params, pi2_step};
use crate::local::rollout::{RolloutId, TaskEnv, sample_rollout};
use crate::local::trajectory::RolloutError;

/// One C-step (line 7 of Algorithm 2): the next local controller from an iteration's samples.
pub trait LocalOptimizer {
    /// The step from `controller`, with `eta` the η the step's search starts from (the last
    /// step's [`StepOutcome::next_eta`]).
    fn step(
        &self,
        problem: &mut StepProblem<'_>,
        controller: &LinearGaussianController,
        eta: f64,
    ) -> Result<StepOutcome, IlqrError>;

    /// A short name for logs.
    fn name(&self) -> &'static str;
}

/// What one C-step sees: the iteration's samples, the dynamics fitted to them, and the task on
/// its system (environment, condition, cost) for optimisers that roll candidates out.
pub struct StepProblem<'a> {
    /// The task's condition on its system: where candidates are rolled out and scored.
    pub task: TaskEnv<'a>,
    /// The dynamics fitted to `samples`.
    pub dynamics: DynamicsRef<'a>,
    /// Each sample's states (T × dX) and actions (T × dU), row-major.
    pub samples: &'a [(&'a [f64], &'a [f64])],
    /// Run seed, task and iteration: they seed the step's own rollouts (`sample` is unused).
    pub ids: RolloutId,
    /// What the LQR steps' KL is measured against: None, the controller being stepped
    /// (SMT-GPS: KL(p_new ‖ p_prev)); Some, another controller (MDGPS: the global policy
    /// linearised at the samples, π̄, so KL(p_new ‖ π̄)).
    pub reference: Option<ControllerRef<'a>>,
    /// The cost expanded around the samples, where the caller has it already (MDGPS's step
    /// adjustment needs it); None: the LQR steps expand it themselves (`kl-bound` around the
    /// samples, `best-eta` around the controller's noiseless rollout).
    pub expansion: Option<&'a CostExpansion>,
    /// The multiplier of ε (MDGPS's step adjustment; 1 for SMT-GPS).
    pub step_mult: f64,
}

impl<'a> StepProblem<'a> {
    /// The iteration the step follows (for errors).
    pub fn iteration(&self) -> usize {
        self.ids.iteration as usize
    }

    /// Whether some sample's final state passes the environment's success test.
    pub fn any_sample_succeeds(&self, dx: usize) -> bool {
        self.samples
            .iter()
            .any(|(xs, _)| xs.len() >= dx && self.task.env.is_success(&xs[xs.len() - dx..]))
    }

    fn lqr_error(&self) -> impl Fn(LqrError) -> IlqrError + use<> {
        let iteration = self.iteration();
        move |source| IlqrError::Lqr { iteration, source }
    }

    fn rollout_error(&self, sample: usize) -> impl Fn(RolloutError) -> IlqrError + use<> {
        let iteration = self.iteration();
        move |source| IlqrError::Rollout {
            iteration,
            sample,
            source,
        }
    }

    /// The cost's expansion an LQR step uses: the caller's [`StepProblem::expansion`] where it
    /// gave one, else the one `expand` makes.
    fn expansion_or(
        &mut self,
        expand: impl FnOnce(&mut Self) -> Result<CostExpansion, IlqrError>,
    ) -> Result<Cow<'a, CostExpansion>, IlqrError> {
        match self.expansion {
            Some(given) => Ok(Cow::Borrowed(given)),
            None => expand(self).map(Cow::Owned),
        }
    }
}

/// What one C-step chose.
#[derive(Debug, Clone)]
pub struct StepOutcome {
    /// The next controller.
    pub controller: LinearGaussianController,
    /// KL(p_new ‖ p_prev) of a `kl-bound` step (None for the others).
    pub kl: Option<f64>,
    /// The η the controller was computed at (NaN for a PI² step, and for a `best-eta` step
    /// when no candidate beat the current controller and it was kept).
    pub eta: f64,
    /// The η the next dual search starts from.
    pub next_eta: f64,
}

impl StepOutcome {
    /// A step that computed no η: the next search starts from `eta` again.
    fn without_eta(controller: LinearGaussianController, eta: f64) -> Self {
        StepOutcome {
            controller,
            kl: None,
            eta: f64::NAN,
            next_eta: eta,
        }
    }
}

impl IlqrConfig {
    /// The C-step's optimiser of `optimizer` (and, for the LQR, `step_rule`).
    pub fn local_optimizer(&self) -> Box<dyn LocalOptimizer> {
        use crate::local::config::Optimizer;
        match self.optimizer {
            Optimizer::Lqr => self.lqr_optimizer(),
            Optimizer::Pi2 => Box::new(Pi2Step::new(self)),
            Optimizer::Pi2Lqr => Box::new(Pi2ThenLqr {
                pi2: Pi2Step::new(self),
                lqr: self.lqr_optimizer(),
            }),
        }
    }

    /// The LQR step of `step_rule`.
    pub fn lqr_optimizer(&self) -> Box<dyn LocalOptimizer> {
        use crate::local::config::StepRule;
        match self.step_rule {
            StepRule::KlBound => Box::new(KlBoundLqr::new(self)),
            StepRule::BestEta => Box::new(BestEtaLqr::new(self)),
        }
    }
}

/// GPS's dual search: the LQR controller, expanded around the samples, whose
/// KL(p_new ‖ p_prev) is within tolerance of ε = kl_step · T; C is the LQR's Q_uu⁻¹.
#[derive(Debug, Clone, PartialEq)]
pub struct KlBoundLqr {
    /// ε per time step.
    pub kl_step: f64,
    /// The backward pass's and the dual search's settings.
    pub options: LqrOptions,
}

impl KlBoundLqr {
    /// From `[ilqr]`: `kl_step`, the default LQR options.
    pub fn new(config: &IlqrConfig) -> Self {
        KlBoundLqr {
            kl_step: config.kl_step,
            options: LqrOptions::default(),
        }
    }
}

impl LocalOptimizer for KlBoundLqr {
    fn step(
        &self,
        problem: &mut StepProblem<'_>,
        controller: &LinearGaussianController,
        eta: f64,
    ) -> Result<StepOutcome, IlqrError> {
        let shape = controller.shape;
        let expansion = problem.expansion_or(|p| {
            let samples = p.samples.iter().copied();
            Ok(CostExpansion::around_samples(p.task.cost, shape, samples))
        })?;
        let epsilon = kl_bound(self.kl_step, shape.t) * problem.step_mult;
        let reference = problem.reference.unwrap_or_else(|| controller.into());
        let step = update(
            problem.dynamics,
            &*expansion,
            reference,
            eta,
            epsilon,
            &self.options,
        )
        .map_err(problem.lqr_error())?;
        Ok(StepOutcome {
            controller: step.controller,
            kl: Some(step.kl),
            eta: step.eta,
            next_eta: step.next_eta,
        })
    }

    fn name(&self) -> &'static str {
        "lqr (kl-bound)"
    }
}

/// Seeds of the `best-eta` scoring rollouts: a stream apart from the iterations' samples.
const EVALUATION_STREAM: u64 = 1 << 40;

/// The η of every rung of the ladder [lo, hi] (decades), lowest first: 10^lo, 10^(lo + ½), …,
/// 10^hi.
pub fn eta_rungs([lo, hi]: [f64; 2]) -> impl Iterator<Item = f64> {
    let rungs = ((hi - lo) * 2.0).round() as usize;
    (0..=rungs).map(move |r| 10f64.powf(lo + 0.5 * r as f64))
}

/// The `best-η` rule's candidates: one LQR backward pass on `dynamics` and `expansion` per η,
/// each minimising the expected cost − η log `reference`.
pub struct EtaLadder<'a> {
    /// The fitted dynamics.
    pub dynamics: DynamicsRef<'a>,
    /// The cost's expansion.
    pub expansion: &'a CostExpansion,
    /// The KL reference (the controller itself, or MDGPS's π̄).
    pub reference: ControllerRef<'a>,
    /// The backward pass's settings.
    pub options: &'a LqrOptions,
}

impl EtaLadder<'_> {
    /// The best-rated candidate of `etas` (its η and controller: K and k from the backward
    /// pass, C kept from `controller`), if one rates lower (`score`, lower is better) than
    /// `controller` itself; None keeps `controller`. A rung whose Q_uu is not positive definite
    /// at any η below 1e16 is skipped.
    pub fn best<E>(
        &self,
        controller: &LinearGaussianController,
        etas: impl IntoIterator<Item = f64>,
        mut score: impl FnMut(&LinearGaussianController) -> Result<f64, E>,
    ) -> Result<Option<(f64, LinearGaussianController)>, E> {
        let mut best_score = score(controller)?;
        let mut best = None;
        for eta in etas {
            let Ok(b) = backward(
                self.dynamics,
                self.expansion,
                self.reference,
                eta,
                self.options,
            ) else {
                continue;
            };
            let mut candidate = controller.clone();
            candidate.gain.copy_from_slice(&b.controller.gain);
            candidate.bias.copy_from_slice(&b.controller.bias);
            let rated = score(&candidate)?;
            if rated < best_score {
                best_score = rated;
                best = Some((b.info.eta, candidate));
            }
        }
        Ok(best)
    }
}

/// The `best-eta` score of `c`: the mean cost of `rollouts` noisy rollouts from `condition`
/// (smoothed by `noise_smoothing`), seeded from `ids`' run seed, task and iteration in a stream
/// of their own (samples 0..rollouts), so every candidate of a step meets the same noise.
pub fn rollout_score(
    task: &mut TaskEnv<'_>,
    c: &LinearGaussianController,
    noise_smoothing: f64,
    ids: RolloutId,
    rollouts: usize,
    noise: &mut Vec<f64>,
) -> Result<f64, (usize, RolloutError)> {
    let mut total = 0.0;
    for j in 0..rollouts {
        let id = RolloutId {
            iteration: EVALUATION_STREAM | ids.iteration,
            sample: j as u64,
            ..ids
        };
        let tr = sample_rollout(task, c, noise_smoothing, id, noise).map_err(|e| (j, e))?;
        total += tr.total_cost();
    }
    Ok(total / rollouts as f64)
}

/// A trust-region search on the system itself: one backward pass per η of the ladder
/// 10^lo, 10^(lo + ½), …, 10^hi around the controller's noiseless rollout, each candidate (its
/// K and k with the current C) scored by the mean cost of `evaluation_rollouts` noisy rollouts
/// with common noise; the best is kept if it beats the current controller on the same noise.
#[derive(Debug, Clone, PartialEq)]
pub struct BestEtaLqr {
    /// [lo, hi], decades of η.
    pub eta_ladder: [f64; 2],
    /// Noisy rollouts that score a candidate.
    pub evaluation_rollouts: usize,
    /// σ of their noise's Gaussian smoothing, in steps.
    pub noise_smoothing: f64,
    /// The backward pass's settings.
    pub options: LqrOptions,
}

impl BestEtaLqr {
    /// From `[ilqr]`: `eta_ladder`, `evaluation_rollouts`, `noise_smoothing`, the default LQR
    /// options.
    pub fn new(config: &IlqrConfig) -> Self {
        BestEtaLqr {
            eta_ladder: config.eta_ladder,
            evaluation_rollouts: config.evaluation_rollouts,
            noise_smoothing: config.noise_smoothing,
            options: LqrOptions::default(),
        }
    }

    /// The mean cost of `c`'s evaluation rollouts ([`rollout_score`]); `noise` is their
    /// buffer.
    fn score(
        &self,
        problem: &mut StepProblem<'_>,
        c: &LinearGaussianController,
        noise: &mut Vec<f64>,
    ) -> Result<f64, IlqrError> {
        rollout_score(
            &mut problem.task,
            c,
            self.noise_smoothing,
            problem.ids,
            self.evaluation_rollouts,
            noise,
        )
        .map_err(|(j, e)| problem.rollout_error(j)(e))
    }
}

impl LocalOptimizer for BestEtaLqr {
    fn step(
        &self,
        problem: &mut StepProblem<'_>,
        controller: &LinearGaussianController,
        eta: f64,
    ) -> Result<StepOutcome, IlqrError> {
        let expansion = problem.expansion_or(|p| {
            let nominal = p
                .task
                .rollout(controller, None)
                .map_err(p.rollout_error(0))?;
            Ok(CostExpansion::around_samples(
                p.task.cost,
                controller.shape,
                [(&nominal.xs[..], &nominal.us[..])],
            ))
        })?;
        let rungs = EtaLadder {
            dynamics: problem.dynamics,
            expansion: &expansion,
            reference: problem.reference.unwrap_or_else(|| controller.into()),
            options: &self.options,
        };
        let mut noise = Vec::new();
        let best = rungs.best(controller, eta_rungs(self.eta_ladder), |c| {
            self.score(problem, c, &mut noise)
        })?;
        Ok(match best {
            Some((eta_used, controller)) => StepOutcome {
                controller,
                kl: None,
                eta: eta_used,
                next_eta: eta_used,
            },
            None => StepOutcome::without_eta(controller.clone(), eta),
        })
    }

    fn name(&self) -> &'static str {
        "lqr (best-eta)"
    }
}

/// PI² on the samples' costs-to-go (no model): the feedforward terms k and C move, K is kept.
#[derive(Debug, Clone, PartialEq)]
pub struct Pi2Step {
    /// PI²'s settings.
    pub params: Pi2Params,
}

impl Pi2Step {
    /// From `[ilqr] pi2_*`.
    pub fn new(config: &IlqrConfig) -> Self {
        Pi2Step {
            params: config.pi2(),
        }
    }
}

impl LocalOptimizer for Pi2Step {
    fn step(
        &self,
        problem: &mut StepProblem<'_>,
        controller: &LinearGaussianController,
        eta: f64,
    ) -> Result<StepOutcome, IlqrError> {
        let iteration = problem.iteration();
        let next = pi2_step(problem.samples, problem.task.cost, controller, &self.params)
            .map_err(|source: Pi2Error| IlqrError::Pi2 { iteration, source })?;
        Ok(StepOutcome::without_eta(next, eta))
    }

    fn name(&self) -> &'static str {
        "pi2"
    }
}

/// PI² while no sample succeeds at T (far from the goal), the LQR step once one does (to add
/// feedback and refine), in the spirit of the GPS reference's PILQR.
pub struct Pi2ThenLqr {
    /// The step far from the goal.
    pub pi2: Pi2Step,
    /// The step once a sample succeeds.
    pub lqr: Box<dyn LocalOptimizer>,
}

impl LocalOptimizer for Pi2ThenLqr {
    fn step(
        &self,
        problem: &mut StepProblem<'_>,
        controller: &LinearGaussianController,
        eta: f64,
    ) -> Result<StepOutcome, IlqrError> {
        if problem.any_sample_succeeds(controller.shape.dx) {
            self.lqr.step(problem, controller, eta)
        } else {
            self.pi2.step(problem, controller, eta)
        }
    }

    fn name(&self) -> &'static str {
        "pi2-lqr"
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::local::config::{Optimizer, StepRule};

    /// Every `optimizer` × `step_rule` of the config builds its implementation.
    #[test]
    fn the_config_chooses_the_optimiser() {
        let name = |optimizer, step_rule| {
            IlqrConfig {
                optimizer,
                step_rule,
                ..IlqrConfig::default()
            }
            .local_optimizer()
            .name()
        };
        assert_eq!(name(Optimizer::Lqr, StepRule::KlBound), "lqr (kl-bound)");
        assert_eq!(name(Optimizer::Lqr, StepRule::BestEta), "lqr (best-eta)");
        assert_eq!(name(Optimizer::Pi2, StepRule::BestEta), "pi2");
        assert_eq!(name(Optimizer::Pi2Lqr, StepRule::KlBound), "pi2-lqr");
        let config = IlqrConfig {
            step_rule: StepRule::BestEta,
            ..IlqrConfig::default()
        };
        let hybrid = Pi2ThenLqr {
            pi2: Pi2Step::new(&config),
            lqr: config.lqr_optimizer(),
        };
        assert_eq!(hybrid.lqr.name(), "lqr (best-eta)");
        assert_eq!(hybrid.pi2.params, config.pi2());
    }

    /// The best-η ladder runs from 10^lo to 10^hi in half-decade steps.
    #[test]
    fn the_best_eta_ladder_has_half_decade_rungs() {
        let config = IlqrConfig {
            eta_ladder: [-1.0, 1.0],
            ..IlqrConfig::default()
        };
        let rungs: Vec<f64> = eta_rungs(BestEtaLqr::new(&config).eta_ladder).collect();
        let want: Vec<f64> = [-1.0, -0.5, 0.0, 0.5, 1.0]
            .iter()
            .map(|e| 10f64.powf(*e))
            .collect();
        assert_eq!(rungs, want);
    }
}
