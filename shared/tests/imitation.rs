//! The global policy imitates the local controller: trained on the pendulum iLQR samples of one
//! condition, the policy alone swings the pendulum up from that condition. The local loop runs
//! with eq. 18 on the unwrapped angle (×1000 at T), the zero start and the KL-bounded step: the
//! settings the shipped config had before its swing-up-and-hold ones, whose single first task
//! the policy does not reproduce alone (it does after the later tasks: docs/notebook.md).

use std::f64::consts::PI;
mod shipped;

use shipped::shipped_config;
use smtgps_shared::local::ilqr::solve_condition;
use smtgps_shared::local::rollout::{RolloutId, TaskEnv, TaskId, sample_rollout};
use smtgps_shared::local::trajectory::rollout_actor;
use smtgps_shared::method::experiment::{initial_controller, make_cost, make_env};
use smtgps_shared::policy::{PolicyConfig, PolicyLearner, TaskData};

#[test]
fn policy_trained_on_ilqr_samples_swings_up_alone() {
    let config = shipped_config(
        "pendulum.toml",
        &[
            ("angle = \"wrapped\"", "angle = \"unwrapped\""),
            ("final_multiplier = 20.0", "final_multiplier = 1000.0"),
            ("hold_window = 40 ", "hold_window = 1 "),
            ("hold_l1 = 1.0", "hold_l1 = 0.0"),
            ("min_iterations = 10 ", "min_iterations = 0 "),
            ("kind = \"cem\"", "kind = \"none\""),
            ("samples = 10 ", "samples = 5 "),
            ("step_rule = \"best-eta\"", "step_rule = \"kl-bound\""),
            ("hold_steps = 20", "hold_steps = 0"),
        ],
        "pendulum-eq18.toml",
    );
    let mut env = make_env(&config).unwrap();
    let index = 0; // θ0 = 0.55π
    let cond = config.conditions()[index].clone();
    let cost = make_cost(&config, &cond);
    let init = initial_controller(&config, env.as_mut(), &cond).unwrap();
    let ilqr = config.ilqr();
    let result = solve_condition(
        &mut TaskEnv {
            env: env.as_mut(),
            condition: &cond,
            cost: cost.as_ref(),
        },
        init,
        ilqr,
        config.dynamics(),
        TaskId {
            run_seed: config.run().seed,
            task: 0,
        },
        |_| {},
    )
    .unwrap();
    assert!(result.succeeded);
    // D_m: the successful samples of the final local controller (its iteration's, and more).
    let mut samples: Vec<_> = result.samples.clone();
    let mut noise = Vec::new();
    for j in 0..60u64 {
        let id = RolloutId {
            run_seed: config.run().seed,
            task: 0,
            iteration: 1000,
            sample: j,
        };
        let s = sample_rollout(
            &mut TaskEnv {
                env: env.as_mut(),
                condition: &cond,
                cost: cost.as_ref(),
            },
            &result.controller,
            ilqr.noise_smoothing,
            id,
            &mut noise,
        )
        .unwrap();
        if env.is_success(s.final_state()) {
            samples.push(s);
        }
    }
    assert!(
        samples.len() >= 40,
        "only {} successful samples",
        samples.len()
    );
    let mut data = TaskData::from_samples(&samples, &result.controller).unwrap();
    data.clip_targets(&[2.0]).unwrap();
    let mut learner = PolicyLearner::new(
        2,
        1,
        PolicyConfig {
            steps_per_task: 10_000,
            ..PolicyConfig::default()
        },
    )
    .unwrap();
    learner.train_task(&data).unwrap();
    let mut policy = learner.policy();
    let traj = rollout_actor(env.as_mut(), &cond, &mut policy, None, cost.as_ref()).unwrap();
    let theta = traj.final_state()[0];
    let wrapped = (theta + PI).rem_euclid(2.0 * PI) - PI;
    assert!(
        wrapped.abs() < 0.1 * PI,
        "the policy alone ends at θ_T = {wrapped} (|θ| ≥ 0.1π)"
    );
}
