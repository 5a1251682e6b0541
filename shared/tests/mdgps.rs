//! A coupled refinement (`inproc::refine_coupled`) on the shipped pendulum config at a small
//! size: it starts from the controller it is given, its S-steps label the kept states too, it
//! keeps the learner's anchors as they were, and its rollouts are seeded after the given
//! iteration (so none repeats one of the solve's).

mod shipped;

use shipped::shipped_config;
use smtgps_shared::config::Config;
use smtgps_shared::local::rollout::{RolloutId, TaskEnv, sample_rollouts};
use smtgps_shared::local::trajectory::Trajectory;
use smtgps_shared::method::drive::Start;
use smtgps_shared::method::experiment::{make_cost, make_env, starting_controller};
use smtgps_shared::method::inproc::refine_coupled;
use smtgps_shared::method::mdgps::MdgpsOptions;
use smtgps_shared::policy::{PolicyLearner, TaskData};

fn small_config() -> Config {
    shipped_config(
        "pendulum.toml",
        &[
            ("kind = \"cem\"", "kind = \"none\""),
            ("hidden = [100, 100]", "hidden = [8]"),
        ],
        "pendulum-small.toml",
    )
}

#[test]
fn a_refinement_starts_from_its_controller_labels_the_kept_states_and_keeps_the_anchors() {
    let config = small_config();
    let mut env = make_env(&config).unwrap();
    let cond = config.conditions()[config.run().task_order[0]].clone();
    let cost = make_cost(&config, &cond);
    let seed = config.run().seed;
    let start = starting_controller(&config, env.as_mut(), &cond, seed, 0).unwrap();
    let n = config.ilqr().samples;
    // `count` rollouts of the start controller seeded at `iteration`.
    let rollouts = |iteration: u64, count: usize| -> Vec<Trajectory> {
        let mut env = make_env(&config).unwrap();
        let first = RolloutId {
            run_seed: seed,
            task: 0,
            iteration,
            sample: 0,
        };
        let smoothing = config.ilqr().noise_smoothing;
        sample_rollouts(
            &mut TaskEnv {
                env: env.as_mut(),
                condition: &cond,
                cost: cost.as_ref(),
            },
            &start,
            smoothing,
            first,
            count,
        )
        .unwrap()
    };
    let kept = rollouts(0, 3);
    let d = env.dims();
    let mut learner = PolicyLearner::new(d.dx, d.du, config.policy().clone()).unwrap();
    let data = TaskData::from_samples(&kept, &start).unwrap();
    learner.train_task_steps(&data, 50).unwrap();
    let anchors = learner.anchors().to_vec();
    let options = MdgpsOptions {
        iterations: 2,
        policy_steps: 20,
        min_step_mult: 0.5,
        max_step_mult: 3.0,
    };
    let mut seen = Vec::new();
    let refine = |learner: &mut PolicyLearner, states, seen: &mut Vec<f64>| {
        refine_coupled(
            &config,
            learner,
            &options,
            0,
            Start {
                controller: start.clone(),
                first_iteration: 7,
                states,
            },
            |r| seen.push(r.conditions[0].mean_cost),
        )
        .unwrap()
    };
    let (controller, labelled) = refine(&mut learner, kept.clone(), &mut seen);
    assert_eq!(seen.len(), 2);
    assert_eq!(
        learner.anchors(),
        &anchors[..],
        "a refinement sets no anchor"
    );
    // The last S-step labels its iteration's N samples and the 3 kept trajectories.
    assert_eq!(labelled.len(), (n + 3) * d.horizon);
    assert_ne!(
        controller.gain, start.gain,
        "the C-steps moved the controller"
    );
    // The first iteration's samples are the given controller's, seeded at iteration 7: their
    // mean cost is that of those rollouts, not of iteration 0's.
    let at = |iteration: u64| {
        let r = rollouts(iteration, n);
        r.iter().map(Trajectory::total_cost).sum::<f64>() / n as f64
    };
    assert_eq!(seen[0], at(7));
    assert_ne!(seen[0], at(0));
    // Without kept states the S-step labels the N samples alone.
    let mut other = PolicyLearner::new(d.dx, d.du, config.policy().clone()).unwrap();
    other.train_task_steps(&data, 50).unwrap();
    let (_, alone) = refine(&mut other, Vec::new(), &mut Vec::new());
    assert_eq!(alone.len(), n * d.horizon);
}
