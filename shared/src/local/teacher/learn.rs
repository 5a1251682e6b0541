//! The learned-model teacher's loop on the environment (docs/design.md §4).
//!
//! 1. Roll out `random_rollouts` sequences of smooth random actions: the first data.
//! 2. Each round: fit the model ([`RffModel`]) to every transition so far; on the model, run the
//!    cross-entropy method (from zero actions and from the last plan) and a box-constrained
//!    iLQR from `starts` generic sequences, the CEM's best and the last plan; take the cheapest
//!    plan (x̄, ū) and its time-varying LQR gains K_t on the model. The teacher is the
//!    linear-Gaussian controller u = ū_t + K_t (x − x̄_t), i.e. K_t and k_t = ū_t − K_t x̄_t.
//!    With `plan_limit` < 1 and `plan_limit_share` > 0 the round plans twice, within
//!    `plan_limit` and at the full limits, and keeps the first unless it costs more than
//!    (1 + share) × the second on the model.
//! 3. Execute it once, noiselessly, on the environment: the only environment steps of a round.
//!    Its transitions join the data. It is verified when it passes the local loop's success
//!    test (x_T and the `hold_steps` states before it).
//!    Under `correct_refine`, once a rollout is verified, a round also corrects a copy of the
//!    model along the best verified rollout ([`RffModel::correct_along`]: it then reproduces
//!    that rollout exactly) and runs the iLQR, within the plan's limits, from that teacher run
//!    on the corrected model alone; the round executes that polished plan when the corrected
//!    model scores it cheaper than the round's global plan.
//! 4. Stop `refine` rounds after the first verified teacher, or after `rounds`; the result is
//!    the cheapest verified teacher (by the cost the environment scored it with), or, if none
//!    was verified, the cheapest executed one (the local loop then takes over from it).
//!
//! Everything draws from one stream per (run seed, task, attempt), so it is reproducible and
//! does not depend on the thread count.

// Row-major matrix arithmetic by index reads as the maths it writes out.
#![allow(clippy::needless_range_loop)]

use crate::local::config::IlqrConfig;
use crate::local::controller::LinearGaussianController;
use crate::local::noise::smoothed_noise;
use crate::local::rollout::TaskEnv;
use crate::local::task_loop::SampleOutcome;
use crate::local::teacher::ModelConfig;
use crate::local::teacher::plan::{
    CemSettings, IlqrSettings, Plan, closed_loop_rollout, cross_entropy_on_model, ilqr_from_starts,
    ilqr_on_model, lqr_gains, starting_sequences,
};
use crate::local::trajectory::{RolloutError, Trajectory, rollout};
use crate::model::rff::{ModelError, RffModel, RffSpec};
use crate::rng::{Rng, mix_seed};
use crate::shape::Shape;
use smtgps_sim::env::Environment;
use thiserror::Error;

/// The teacher could not be found.
#[derive(Debug, Error)]
pub enum TeacherError {
    /// A rollout on the environment failed.
    #[error(transparent)]
    Rollout(#[from] RolloutError),
    /// The model could not be fitted.
    #[error("the learned model: {0}")]
    Model(#[from] ModelError),
    /// The LQR gains about the plan do not exist.
    #[error(
        "round {round}: the LQR about the model's plan has a Q_uu that is not positive definite"
    )]
    Gains {
        /// The round.
        round: usize,
    },
}

/// One round of the loop, as reported.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TeacherRound {
    /// The plan's cost on the model.
    pub model_cost: f64,
    /// The full-limit plan's cost on the model, when the round planned at both limits
    /// (`plan_limit_share`); the round's plan is the full-limit one when the two are equal.
    pub full_limit_cost: Option<f64>,
    /// The executed teacher's cost on the environment.
    pub cost: f64,
    /// Whether it passed the success test.
    pub succeeded: bool,
    /// Environment steps so far (all rounds, the random rollouts included).
    pub steps: usize,
}

/// What the loop found.
#[derive(Debug, Clone)]
pub struct Teacher {
    /// The controller, C = variance · I.
    pub controller: LinearGaussianController,
    /// Whether it passed the success test on the environment.
    pub verified: bool,
    /// Its cost on the environment.
    pub cost: f64,
    /// Every round.
    pub rounds: Vec<TeacherRound>,
    /// Environment steps taken (rollouts × (T − 1)).
    pub steps: usize,
}

/// Seeds of the teacher's streams: apart from the iterations' and the search's.
const TEACHER_STREAM: u64 = 0x7EAC_4E20_0000_0003;

/// The best teacher executed so far (module docs, step 4).
struct Best {
    /// Whether its rollout passed the success test.
    verified: bool,
    /// Its cost on the environment.
    cost: f64,
    controller: LinearGaussianController,
    /// The plan it was made from.
    plan: Plan,
    /// Its rollout on the environment.
    rollout: Trajectory,
}

/// Transitions gathered so far.
#[derive(Default)]
struct Data {
    xs: Vec<f64>,
    us: Vec<f64>,
    next: Vec<f64>,
}

impl Data {
    fn add(&mut self, tr: &Trajectory) {
        let (t_len, dx, du) = (tr.shape.t, tr.shape.dx, tr.shape.du);
        for t in 0..t_len - 1 {
            self.xs.extend_from_slice(&tr.xs[t * dx..(t + 1) * dx]);
            self.us.extend_from_slice(&tr.us[t * du..(t + 1) * du]);
            self.next
                .extend_from_slice(&tr.xs[(t + 1) * dx..(t + 2) * dx]);
        }
    }
}

/// The controller u = ū_t + K_t (x − x̄_t) of `plan` with gains `gain`, C = variance · I.
pub fn plan_controller(
    plan: &Plan,
    gain: &[f64],
    shape: Shape,
    variance: f64,
) -> LinearGaussianController {
    let (dx, du) = (shape.dx, shape.du);
    let mut c = LinearGaussianController::zero(shape, variance);
    c.gain.copy_from_slice(gain);
    for t in 0..shape.t {
        for i in 0..du {
            let kx: f64 = (0..dx)
                .map(|j| gain[t * du * dx + i * dx + j] * plan.xs[t * dx + j])
                .sum();
            c.bias[t * du + i] = plan.us[t * du + i] - kx;
        }
    }
    c
}

/// Runs the loop at `condition` (module docs): `cost` scores plans and executions, `ilqr` gives
/// the success test, `limits` the actuator's bounds, `variance` the teacher's C = variance · I.
pub fn learn_teacher(
    task: &mut TaskEnv<'_>,
    ilqr: &IlqrConfig,
    limits: &[f64],
    config: &ModelConfig,
    variance: f64,
    seeds: (u64, u64, usize),
) -> Result<Teacher, TeacherError> {
    let env: &mut dyn Environment = &mut *task.env;
    let (condition, cost) = (task.condition, task.cost);
    let (run_seed, task, attempt) = seeds;
    let d = env.dims();
    let shape = Shape::new(d.horizon, d.dx, d.du);
    let (t_len, du) = (shape.t, shape.du);
    let stream = mix_seed(run_seed, &[task, attempt as u64], TEACHER_STREAM);
    let mut rng = Rng::new(stream);
    let plan_limits: Vec<f64> = (0..du)
        .map(|j| limits.get(j).copied().unwrap_or(f64::INFINITY) * config.plan_limit)
        .collect();
    let full_limits: Vec<f64> = (0..du)
        .map(|j| limits.get(j).copied().unwrap_or(f64::INFINITY))
        .collect();
    let spec = RffSpec {
        dx: shape.dx,
        du,
        features: config.observation,
        input_scale: config.input_scale.clone(),
        limits: limits.to_vec(),
        count: config.features,
        length_scale: config.length_scale,
        ridge: config.ridge,
    };
    let per_rollout = t_len - 1;
    let mut steps = 0;
    let mut data = Data::default();
    let mut noise = vec![0.0; t_len * du];
    for _ in 0..config.random_rollouts {
        smoothed_noise(&mut rng, t_len, du, config.random_smoothing, &mut noise);
        let mut c = LinearGaussianController::zero(shape, 1.0);
        for (i, b) in c.bias.iter_mut().enumerate() {
            let l = limits.get(i % du).copied().unwrap_or(1.0);
            let l = if l.is_finite() { l } else { 1.0 };
            *b = (noise[i] * l).clamp(-l, l);
        }
        data.add(&rollout(env, condition, &c, None, cost)?);
        steps += per_rollout;
    }
    env.reset(condition)
        .map_err(|source| RolloutError::Sim { t: 0, source })?;
    let mut x0 = vec![0.0; shape.dx];
    env.observe(&mut x0)
        .map_err(|source| RolloutError::Sim { t: 0, source })?;

    let cem = CemSettings {
        population: config.cem_population,
        elites: config.cem_elites,
        rounds: config.cem_rounds,
        spread: config.cem_spread,
        smoothing: config.cem_smoothing,
        keep: config.cem_keep,
    };
    let ilqr_settings = IlqrSettings {
        iterations: config.ilqr_iterations,
        tolerance: config.ilqr_tolerance,
        prune_at: config.prune_at,
        prune_ratio: config.prune_ratio,
    };
    let mut rounds = Vec::new();
    let mut best: Option<Best> = None;
    let mut last: Option<Plan> = None;
    let mut first_success: Option<usize> = None;
    for round in 0..config.rounds {
        let model = RffModel::fit(
            &spec,
            &data.xs,
            &data.us,
            &data.next,
            mix_seed(stream, &[round as u64], 1),
        )?;
        // Seed the search with the best verified plan so far, else the last one.
        let seed_plan = best
            .as_ref()
            .filter(|b| b.verified)
            .map(|b| b.plan.us.clone())
            .or_else(|| last.as_ref().map(|p| p.us.clone()));
        let two = config.plan_limit < 1.0 && config.plan_limit_share > 0.0;
        let mut plan_at = |bounds: &[f64], salt: u64| {
            let mut means = vec![vec![0.0; t_len * du]];
            means.extend(seed_plan.clone());
            let found = cross_entropy_on_model(
                &model,
                cost,
                &x0,
                &means,
                bounds,
                &cem,
                mix_seed(stream, &[round as u64], salt),
            );
            let mut starts = starting_sequences(t_len, du, bounds, config.starts, &mut rng);
            starts.extend(seed_plan.clone());
            starts.push(found.us);
            ilqr_from_starts(&model, cost, &x0, &starts, bounds, &ilqr_settings)
        };
        let mut plan = plan_at(&plan_limits, 2);
        let mut full_limit_cost = None;
        if two {
            let full = plan_at(&full_limits, 3);
            full_limit_cost = Some(full.cost);
            if plan.cost > (1.0 + config.plan_limit_share) * full.cost {
                plan = full;
            }
        }
        // `correct_refine`, once a rollout is verified: the best verified teacher polished on
        // the model corrected along its rollout (module docs, step 3), executed instead of the
        // plan above when the corrected model scores it cheaper. The iLQR starts from the
        // teacher itself run on the corrected model, which is its rollout wherever the rollout's
        // actions were within the plan's limits.
        if let Some(b) = best
            .as_ref()
            .filter(|b| b.verified && config.correct_refine)
        {
            let mut corrected = model.clone();
            corrected.correct_along(&b.rollout.xs, &b.rollout.us);
            let start =
                closed_loop_rollout(&corrected, cost, &b.plan, &b.controller.gain, &plan_limits);
            let polished = ilqr_on_model(
                &corrected,
                cost,
                &x0,
                &start.us,
                &plan_limits,
                &ilqr_settings,
            );
            if polished.cost < plan.cost {
                plan = polished;
            }
        }
        // The correction moves predictions, not Jacobians: the gains are the model's either way.
        let gain = lqr_gains(&model, cost, &plan).ok_or(TeacherError::Gains { round })?;
        let controller = plan_controller(&plan, &gain, shape, variance);
        let tr = rollout(env, condition, &controller, None, cost)?;
        steps += per_rollout;
        data.add(&tr);
        let outcome = SampleOutcome::of(env, ilqr, &tr.xs, &tr.costs);
        rounds.push(TeacherRound {
            model_cost: plan.cost,
            full_limit_cost,
            cost: outcome.cost,
            succeeded: outcome.succeeded,
            steps,
        });
        let better = best.as_ref().is_none_or(|b| {
            (outcome.succeeded && !b.verified)
                || (outcome.succeeded == b.verified && outcome.cost < b.cost)
        });
        if better {
            best = Some(Best {
                verified: outcome.succeeded,
                cost: outcome.cost,
                controller,
                plan: plan.clone(),
                rollout: tr,
            });
        }
        last = Some(plan);
        if outcome.succeeded && first_success.is_none() {
            first_success = Some(round);
        }
        if first_success.is_some_and(|f| round >= f + config.refine) {
            break;
        }
    }
    let Best {
        verified,
        cost,
        controller,
        ..
    } = best.expect("rounds >= 1 (validated)");
    Ok(Teacher {
        controller,
        verified,
        cost,
        rounds,
        steps,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::method::experiment::{make_env, make_search_cost};
    use std::path::Path;

    /// The teacher of the π start (condition 3) under `config`, C = 1e-4 I, seeds (1, 3, 0).
    fn pi_teacher(config: &Config, env: &mut dyn Environment) -> Teacher {
        let cond = config.conditions()[3].clone();
        let cost = make_search_cost(config, &cond);
        let (limits, ilqr) = (config.action_limits(), config.ilqr());
        let mut task = TaskEnv {
            env,
            condition: &cond,
            cost: cost.as_ref(),
        };
        learn_teacher(&mut task, ilqr, &limits, config.model(), 1e-4, (1, 3, 0)).unwrap()
    }

    /// A shipped pendulum config's settings.
    fn shipped(name: &str) -> crate::config::PendulumConfig {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../configs")
            .join(name);
        match Config::load(path).expect("shipped config") {
            Config::Pendulum(p) => p,
            _ => panic!("{name} is a pendulum config"),
        }
    }

    /// The teacher is exactly the controller it claims: rolled out again it reproduces its
    /// verified cost, and it takes (random_rollouts + rounds run) × (T − 1) steps, as counted by
    /// the environment itself.
    #[test]
    fn the_pendulum_teacher_swings_up_within_a_thousand_steps() {
        let mut p = shipped("pendulum.toml");
        p.model.observation = crate::model::features::Features::AngleTrig;
        p.model.input_scale = vec![1.0, 1.0, 0.125];
        let config = Config::Pendulum(p);
        let mut env = make_env(&config).unwrap();
        let before = smtgps_sim::counter::steps_taken();
        let t = pi_teacher(&config, env.as_mut());
        let cond = config.conditions()[3].clone();
        let cost = make_search_cost(&config, &cond);
        let counted = smtgps_sim::counter::steps_taken() - before;
        assert!(t.verified, "{:?}", t.rounds);
        assert_eq!(t.steps, (1 + t.rounds.len()) * 99);
        // Other tests in this process step environments too: the counter is at least ours.
        assert!(counted >= t.steps as u64);
        assert!(t.steps <= 1000, "{} steps: {:?}", t.steps, t.rounds);
        let again = rollout(env.as_mut(), &cond, &t.controller, None, cost.as_ref()).unwrap();
        assert_eq!(again.total_cost(), t.cost);
    }

    /// `plan_limit_share`: within half the torque the π start needs several swings, so each
    /// round's plan within the limit costs far more on the model than the full-limit plan, and
    /// with a share of 5 % every round takes the full-limit plan; with a share no plan can
    /// exceed, every round keeps the plan within the limit. Without a share nothing is planned
    /// at the full limits.
    #[test]
    fn the_plan_within_the_limit_is_kept_only_within_its_share_of_the_full_limit_cost() {
        let mut p = shipped("pendulum-model.toml");
        p.model.plan_limit = 0.5;
        p.model.rounds = 1;
        p.model.starts = 8;
        p.model.cem_population = 60;
        p.model.cem_elites = 10;
        p.model.ilqr_iterations = 30;
        let teacher_with = |share: f64| {
            let mut p = p.clone();
            p.model.plan_limit_share = share;
            let config = Config::Pendulum(p);
            pi_teacher(&config, make_env(&config).unwrap().as_mut())
        };
        for r in &teacher_with(0.0).rounds {
            assert_eq!(r.full_limit_cost, None);
        }
        for r in &teacher_with(0.05).rounds {
            let full = r.full_limit_cost.expect("planned at both limits");
            assert_eq!(r.model_cost, full, "{r:?}: the full-limit plan is taken");
        }
        for r in &teacher_with(1e9).rounds {
            let full = r.full_limit_cost.expect("planned at both limits");
            assert!(
                r.model_cost > 1.05 * full,
                "{r:?}: the plan within the limit is kept"
            );
        }
    }
}
