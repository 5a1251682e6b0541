//! MDGPS learns (issue 12): `inproc::run_mdgps` at a test's size trains a global policy that
//! alone (noiselessly) succeeds from two conditions trained together, where the untrained
//! policy succeeds from neither: on the shipped peg config, and on the shipped pendulum config.
//!
//! On the pendulum the C-step follows the config's `[ilqr] step_rule = "best-eta"`. With the
//! dual search instead (seeds 1–3, 20–50 iterations, 500–4000 Adam steps per S-step, kl_step
//! 0.2–16, 5–20 samples, the search's start or the zero controller), the local controllers kept
//! losing their successes and the policy alone held both conditions for at most a few
//! iterations in a row.

mod shipped;

use shipped::shipped_config;
use smtgps_shared::config::Config;
use smtgps_shared::local::trajectory::rollout_actor;
use smtgps_shared::method::experiment::{make_cost, make_env};
use smtgps_shared::method::inproc::run_mdgps;
use smtgps_shared::method::mdgps::MdgpsOptions;
use smtgps_shared::policy::PolicyLearner;

/// The shipped peg config on conditions 0 and 1, with a [64, 64] policy (shipped: [256, 256]).
fn small_peg_config() -> Config {
    shipped_config(
        "peg.toml",
        &[
            ("task_order = [0, 1, 2, 3]", "task_order = [0, 1]"),
            ("hidden = [256, 256]", "hidden = [64, 64]"),
        ],
        "peg-small.toml",
    )
}

/// The learner's policy alone, noiseless, from each condition of the run: (condition, final
/// goal error, success).
fn policy_alone(config: &Config, learner: &PolicyLearner) -> Vec<(usize, f64, bool)> {
    let mut env = make_env(config).expect("env");
    let conditions = config.conditions();
    let mut policy = learner.policy();
    let mut out = Vec::new();
    for &c in &config.run().task_order {
        let cost = make_cost(config, &conditions[c]);
        let tr = rollout_actor(
            env.as_mut(),
            &conditions[c],
            &mut policy,
            None,
            cost.as_ref(),
        )
        .expect("policy rollout");
        let x = tr.final_state();
        out.push((c, env.goal_error(x), env.is_success(x)));
    }
    out
}

/// A fresh learner for `config`, whose policy alone succeeds from none of its conditions.
fn untrained_learner(config: &Config) -> PolicyLearner {
    let d = make_env(config).expect("env").dims();
    let learner = PolicyLearner::new(d.dx, d.du, config.policy().clone()).expect("learner");
    let untrained = policy_alone(config, &learner);
    assert!(
        untrained.iter().all(|&(_, _, ok)| !ok),
        "the untrained policy already succeeds: {untrained:?}"
    );
    learner
}

/// `iterations` iterations of `policy_steps` Adam steps per S-step, the step multiplier in
/// [0.5, 3] as `smtgps mdgps`.
fn options(iterations: usize, policy_steps: usize) -> MdgpsOptions {
    MdgpsOptions {
        iterations,
        policy_steps,
        min_step_mult: 0.5,
        max_step_mult: 3.0,
    }
}

/// 15 MDGPS iterations (5 samples per condition each, 1000 Adam steps per S-step, the step
/// multiplier in [0.5, 3] as `smtgps mdgps`) from the untrained policy, which fails from both
/// conditions (measured final distances 0.653 and 0.668 m; success: < 0.06 m). Measured (seed
/// 1): the policy alone first succeeds on condition 0 after the 8th iteration and on both
/// after the 11th, and stays so through the 15th; final distances 0.0100 m and 0.0142 m (run on
/// to 20 iterations, it loses condition 0 after the 16th and the 20th).
/// (Seeds 2, 4, 5 also end on both; seed 3's C-step fails in its 13th iteration, Q_uu not
/// positive definite.) About 11 s in release beside other jobs.
#[test]
fn mdgps_trains_a_policy_that_inserts_the_peg_from_both_conditions() {
    let config = small_peg_config();
    let mut learner = untrained_learner(&config);
    let options = options(15, 1000);
    let mut iterations = 0;
    let controllers = run_mdgps(&config, &mut learner, &options, |_| {
        iterations += 1;
    })
    .expect("MDGPS runs");
    assert_eq!((iterations, controllers.len()), (15, 2));
    let trained = policy_alone(&config, &learner);
    for (c, error, ok) in trained {
        assert!(
            ok,
            "condition {c}: the trained policy alone ends {error:.4} m from the target"
        );
    }
}

/// The shipped pendulum config on conditions 0 and 1 (0.55π and 0.7π).
fn two_pendulum_conditions() -> Config {
    shipped_config(
        "pendulum.toml",
        &[("task_order = [0, 1, 2, 3]", "task_order = [0, 1]")],
        "pendulum-two.toml",
    )
}

/// 30 MDGPS iterations (10 samples per condition, 2000 Adam steps per S-step, best-η C-steps
/// against the policy's linearisation) from the untrained policy. Measured, the policy alone on
/// both conditions after each iteration, seeds 1–5: every seed ends on both, having held both
/// for the last 17, 5, 2, 21 and 19 iterations (seed 1 first holds both after the 2nd, and from
/// the 14th on). About 8 s in release.
#[test]
fn mdgps_trains_a_policy_that_swings_up_from_both_pendulum_conditions() {
    let config = two_pendulum_conditions();
    let mut learner = untrained_learner(&config);
    let options = options(30, 2000);
    let mut both = Vec::new();
    run_mdgps(&config, &mut learner, &options, |r| {
        both.push(r.conditions.iter().all(|c| c.policy_success));
    })
    .expect("MDGPS runs");
    assert_eq!(both.len(), 30);
    let trained = policy_alone(&config, &learner);
    for (c, error, ok) in trained {
        assert!(
            ok,
            "condition {c}: the trained policy alone ends {error:.4} rad from upright"
        );
    }
    let held = both.iter().rev().take_while(|&&b| b).count();
    assert!(
        held >= 10,
        "both held only for the last {held} iterations: {both:?}"
    );
}
