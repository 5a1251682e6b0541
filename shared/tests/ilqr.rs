//! The trajectory-centric loop end to end on the pendulum, and its error paths.

use smtgps_shared::local::rollout::{TaskEnv, TaskId};
use std::f64::consts::PI;
use std::path::Path;

use smtgps_shared::config::Config;
use smtgps_shared::local::config::{IlqrConfig, Optimizer};
use smtgps_shared::local::controller::LinearGaussianController;
use smtgps_shared::local::error::IlqrError;
use smtgps_shared::local::ilqr::{
    ConditionResult, GuessedDynamicsInit, initial_controller_guessed, solve_condition,
};
use smtgps_shared::local::trajectory::RolloutError;
use smtgps_shared::method::experiment::{make_cost, make_env, starting_controller};
use smtgps_shared::shape::Shape;
use smtgps_sim::env::{Environment, SimError};

fn config(name: &str) -> Config {
    Config::load(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../configs")
            .join(name),
    )
    .expect("shipped config loads")
}

/// `solve_condition` on condition `cond` of `config` in `env` (the cost the config gives it)
/// from `init` with `ilqr` and the config's dynamics, seeded by `(run_seed, task)`, reporting
/// nothing.
fn solve(
    config: &Config,
    env: &mut dyn Environment,
    cond: &[f64],
    init: LinearGaussianController,
    ilqr: &IlqrConfig,
    (run_seed, task): (u64, u64),
) -> Result<ConditionResult, IlqrError> {
    let cost = make_cost(config, cond);
    solve_condition(
        &mut TaskEnv {
            env,
            condition: cond,
            cost: cost.as_ref(),
        },
        init,
        ilqr,
        config.dynamics(),
        TaskId { run_seed, task },
        |_| {},
    )
}

/// Swing-up from each Table I angle with N = 5 samples per iteration, seeded: every condition
/// succeeds (|θ_T| < 0.1π on all five samples of the final controller) within 30 iterations.
#[test]
fn pendulum_swing_up_succeeds_on_all_four_conditions() {
    let config = config("pendulum.toml");
    let mut env = make_env(&config).unwrap();
    for (task, cond) in config.conditions().iter().enumerate() {
        let init = starting_controller(&config, env.as_mut(), cond, config.run().seed, task as u64)
            .unwrap();
        let mut ilqr = config.ilqr().clone();
        ilqr.max_iterations = 30;
        let result = solve(
            &config,
            env.as_mut(),
            cond,
            init,
            &ilqr,
            (config.run().seed, task as u64),
        )
        .unwrap();
        assert!(
            result.succeeded,
            "condition {task} not solved: {:?}",
            result.iterations
        );
        for s in &result.samples {
            let theta = s.final_state()[0];
            let wrapped = (theta + PI).rem_euclid(2.0 * PI) - PI;
            assert!(wrapped.abs() < 0.1 * PI, "condition {task}: θ_T = {theta}");
        }
        // The costs came down from the first iteration's.
        let first = result.iterations[0].mean_cost;
        let last = result.iterations.last().unwrap().mean_cost;
        assert!(last < first, "condition {task}: cost {first} -> {last}");
    }
}

/// The same seed gives the same result; another seed gives other samples.
#[test]
fn the_loop_is_deterministic_per_seed() {
    let config = config("pendulum.toml");
    let run = |seed: u64| {
        let mut env = make_env(&config).unwrap();
        let cond = &config.conditions()[3];
        let init = starting_controller(&config, env.as_mut(), cond, seed, 0).unwrap();
        let mut ilqr = config.ilqr().clone();
        ilqr.max_iterations = 3;
        solve(&config, env.as_mut(), cond, init, &ilqr, (seed, 0)).unwrap()
    };
    let (a, b, c) = (run(7), run(7), run(8));
    assert_eq!(a.controller, b.controller);
    assert_eq!(a.iterations, b.iterations);
    assert_ne!(a.iterations[0].mean_cost, c.iterations[0].mean_cost);
}

/// A NaN in the controller reaches the environment as a named error, not a NaN trajectory.
#[test]
fn a_nan_controller_is_a_named_error() {
    let config = config("pendulum.toml");
    let mut env = make_env(&config).unwrap();
    let cond = &config.conditions()[0];
    let mut init = LinearGaussianController::zero(Shape::new(100, 2, 1), 1.0);
    init.bias[10] = f64::NAN;
    let err = solve(&config, env.as_mut(), cond, init, config.ilqr(), (1, 0)).unwrap_err();
    match &err {
        IlqrError::Rollout {
            iteration: 0,
            sample: 0,
            source:
                RolloutError::Sim {
                    t: 10,
                    source: SimError::NonFiniteAction { index: 0, .. },
                },
        } => {}
        other => panic!("unexpected error: {other}"),
    }
    assert!(err.to_string().contains("step 10"), "{err}");
}

/// The guessed-dynamics controller holds x0: at x0 its mean action is zero, and it stabilises
/// the guessed double integrator (the closed loop's state decays back to x0).
#[test]
fn guessed_dynamics_controller_holds_the_initial_state() {
    let (dx, du, t_len, dt) = (6, 2, 60, 0.05);
    let x0 = [0.3, -0.7, 0.0, 0.0, 1.0, 2.0];
    let init = GuessedDynamicsInit {
        gains: vec![0.5, 2.0],
        init_var: 1.0,
        stiffness: 1.0,
        stiffness_vel: 0.5,
        final_weight: 50.0,
    };
    let c = initial_controller_guessed(Shape::new(t_len, dx, du), &x0, dt, &init).unwrap();
    let mut u = [0.0; 2];
    for t in 0..t_len {
        c.action(t, &x0, None, &mut u);
        assert!(u.iter().all(|v| v.abs() < 1e-9), "t {t}: {u:?}");
    }
    // Perturb the joint angles and run the guessed dynamics in closed loop.
    let mut x = x0;
    x[0] += 0.2;
    x[1] -= 0.1;
    let err0 = ((x[0] - x0[0]).powi(2) + (x[1] - x0[1]).powi(2)).sqrt();
    for t in 0..t_len - 1 {
        c.action(t, &x, None, &mut u);
        for j in 0..du {
            let g = init.gains[j];
            x[j] += dt * x[du + j] + dt * dt * g * u[j];
            x[du + j] += dt * g * u[j];
        }
    }
    let err = ((x[0] - x0[0]).powi(2) + (x[1] - x0[1]).powi(2)).sqrt();
    assert!(err < 0.5 * err0, "not pulled back: {err0} -> {err}");
    // The covariance is positive definite at every step.
    for t in 0..t_len {
        let cv = &c.covar[t * 4..(t + 1) * 4];
        assert!(cv[0] > 0.0 && cv[0] * cv[3] - cv[1] * cv[2] > 0.0);
    }
}

/// The shipped pendulum loop (the cross-entropy start, then the C-step until the samples hold
/// upright over their last 20 steps) swings up from 0.7π AND holds, with each optimiser: the
/// final controller's mean rollout is within 0.1π of upright from step 80 or earlier to the end
/// of the horizon. `change` adjusts the shipped `[ilqr]` for the optimiser; `plain_cost` takes
/// eq. 18 as written (final multiplier 1 at x_T only, no precision term, the search on the same
/// cost).
fn swings_up_and_holds_from_0_7_pi(plain_cost: bool, change: impl Fn(&mut IlqrConfig)) -> usize {
    let mut config = config("pendulum.toml");
    if plain_cost {
        let smtgps_shared::config::Config::Pendulum(c) = &mut config else {
            panic!("a pendulum config");
        };
        c.cost.final_multiplier = 1.0;
        c.cost.hold_window = 1;
        c.cost.hold_l1 = 0.0;
        c.search.cost = smtgps_shared::local::search::SearchCost::Training;
    }
    let mut ilqr = config.ilqr().clone();
    change(&mut ilqr);
    let mut env = make_env(&config).unwrap();
    let cond = &config.conditions()[1];
    assert!((cond[0] - 0.7 * PI).abs() < 1e-12);
    let cost = make_cost(&config, cond);
    let seed = config.run().seed;
    let init = starting_controller(&config, env.as_mut(), cond, seed, 1).unwrap();
    let result = solve(&config, env.as_mut(), cond, init, &ilqr, (seed, 1)).unwrap();
    assert!(
        result.succeeded,
        "{:?}: {:?}",
        ilqr.optimizer,
        result.iterations.last()
    );
    let mean = smtgps_shared::local::trajectory::rollout(
        env.as_mut(),
        cond,
        &result.controller,
        None,
        cost.as_ref(),
    )
    .unwrap();
    let upright = |t: usize| smtgps_shared::cost::wrap_angle(mean.x(t)[0]).abs() < 0.1 * PI;
    let from = (0..100)
        .rev()
        .take_while(|&t| upright(t))
        .last()
        .unwrap_or(100);
    assert!(
        from <= 80,
        "{:?}: upright only from step {from}",
        ilqr.optimizer
    );
    result.iterations.len()
}

#[test]
fn the_lqr_step_swings_up_and_holds_from_0_7_pi() {
    swings_up_and_holds_from_0_7_pi(false, |c| c.optimizer = Optimizer::Lqr);
    swings_up_and_holds_from_0_7_pi(true, |c| c.optimizer = Optimizer::Lqr);
}

/// PI² alone keeps K (here the search's K = 0), so it cannot add the feedback that holding an
/// unstable equilibrium under noise needs; what it must do is descend: from the search's start
/// at 0.7π, its samples' mean cost falls over the iterations (measured: 211 → 167 in 50).
#[test]
fn the_pi2_step_lowers_the_cost_of_its_samples() {
    let config = config("pendulum.toml");
    let mut ilqr = config.ilqr().clone();
    ilqr.optimizer = Optimizer::Pi2;
    ilqr.samples = 20;
    ilqr.max_iterations = 40;
    let mut env = make_env(&config).unwrap();
    let cond = &config.conditions()[1];
    let cost = make_cost(&config, cond);
    let seed = config.run().seed;
    let init = starting_controller(&config, env.as_mut(), cond, seed, 1).unwrap();
    let mut costs = Vec::new();
    let result = solve_condition(
        &mut TaskEnv {
            env: env.as_mut(),
            condition: cond,
            cost: cost.as_ref(),
        },
        init.clone(),
        &ilqr,
        config.dynamics(),
        TaskId {
            run_seed: seed,
            task: 1,
        },
        |r| costs.push(r.mean_cost),
    )
    .unwrap();
    let first = costs[0];
    let last: f64 = costs[costs.len() - 5..].iter().sum::<f64>() / 5.0;
    assert!(last < 0.9 * first, "mean cost {first} → {last}: {costs:?}");
    // K is untouched; k moved.
    assert_eq!(result.controller.gain, init.gain);
    assert_ne!(result.controller.bias, init.bias);
}

#[test]
fn the_pi2_lqr_hybrid_swings_up_and_holds_from_0_7_pi() {
    // The search's open-loop start does not succeed at T under noise, so the hybrid takes PI²
    // steps first: its path differs from the LQR step's. On eq. 18 as written: under the
    // shipped hold window (× 20 over the last 40 steps) the hybrid's PI² phase does not reach
    // the hold in 50 iterations from this start (docs/notebook.md).
    let hybrid = swings_up_and_holds_from_0_7_pi(true, |c| c.optimizer = Optimizer::Pi2Lqr);
    let lqr = swings_up_and_holds_from_0_7_pi(true, |c| c.optimizer = Optimizer::Lqr);
    assert_ne!(hybrid, lqr, "the hybrid took no PI² step");
}

/// D_m's extra rollouts (`[pipeline] collect_noise`): scale 1 gives exactly the iteration's
/// seeded samples, scale 0 the controller's noiseless rollout, and at scale s the first
/// action's deviation from the controller's mean is s times the one at scale 1 (a zero
/// controller with a small covariance, so no action reaches the torque limit).
#[test]
fn collect_rollouts_scale_the_samples_noise_and_only_it() {
    use smtgps_shared::local::rollout::{RolloutId, TaskEnv, collect_rollouts, sample_rollouts};
    use smtgps_shared::local::trajectory::rollout;
    let config = config("pendulum.toml");
    let mut env = make_env(&config).unwrap();
    let cond = config.conditions()[1].clone();
    let cost = make_cost(&config, &cond);
    let d = env.dims();
    let controller = LinearGaussianController::zero(Shape::new(d.horizon, d.dx, d.du), 1e-4);
    let first = RolloutId {
        run_seed: 7,
        task: 1,
        iteration: 2,
        sample: 10,
    };
    let smoothing = config.ilqr().noise_smoothing;
    let mut task = TaskEnv {
        env: env.as_mut(),
        condition: &cond,
        cost: cost.as_ref(),
    };
    let mut at =
        |scale: f64| collect_rollouts(&mut task, &controller, smoothing, first, 3, scale).unwrap();
    let (one, zero, three) = (at(1.0), at(0.0), at(3.0));
    let samples = sample_rollouts(&mut task, &controller, smoothing, first, 3).unwrap();
    let mean = rollout(env.as_mut(), &cond, &controller, None, cost.as_ref()).unwrap();
    for j in 0..3 {
        assert_eq!(one[j].us, samples[j].us, "scale 1 is the seeded sample {j}");
        assert_eq!(zero[j].us, mean.us, "scale 0 is the controller's mean");
        let (u1, u3) = (one[j].u(0)[0], three[j].u(0)[0]);
        assert!(u1.abs() > 1e-4 && u1.abs() < 0.1, "sample {j}: u_0 = {u1}");
        assert!(
            (u3 - 3.0 * u1).abs() < 1e-12,
            "sample {j}: {u3} against 3 × {u1}"
        );
    }
    assert_ne!(one[0].us, one[1].us, "each rollout has its own noise");
}
