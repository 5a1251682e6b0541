//! Unit tests of the library, in-process.

use super::*;
use smtgps_shared::local::ilqr::solve_condition;
use smtgps_shared::local::rollout::{TaskEnv, TaskId};
use smtgps_shared::method::experiment::{make_cost, make_env};
use smtgps_wire::{ControlCommand, split_controller};
use std::path::Path;

#[test]
fn buffers_the_iteration_trains_on_its_successes_and_republishes() {
    let config = Config::load_with_sets(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/pendulum.toml"),
        &["policy.steps_per_task=50", "pipeline.collect_samples=0"],
    )
    .unwrap();
    let mut env = make_env(&config).unwrap();
    let cond = config.conditions()[0].clone();
    let cost = make_cost(&config, &cond);
    let init =
        smtgps_shared::method::experiment::starting_controller(&config, env.as_mut(), &cond, 1, 0)
            .unwrap();
    let r = solve_condition(
        &mut TaskEnv {
            env: env.as_mut(),
            condition: &cond,
            cost: cost.as_ref(),
        },
        init,
        config.ilqr(),
        config.dynamics(),
        TaskId {
            run_seed: 1,
            task: 0,
        },
        |_| {},
    )
    .unwrap();
    let k = (r.iterations.len() - 1) as u32;
    let mut core = Learner::new(&config).unwrap();
    let shape = core.shape();
    let c = &r.controller;
    let cp: Vec<f64> = [&c.gain[..], &c.bias, &c.covar, &c.chol_covar, &c.inv_covar].concat();
    core.on_controller((0, k), &split_controller(&cp, shape).unwrap());
    let go = Control {
        command: ControlCommand::SetPhase as u32,
        phase: Phase::PolicyTraining as u32,
        task: 0,
        iteration: k,
        ..Default::default()
    };
    core.on_control(&go);
    assert!(matches!(core.poll(), Poll::Nothing), "no samples yet");
    for (s, tr) in r.samples.iter().enumerate() {
        let p: Vec<f64> = [&tr.xs[..], &tr.us, &tr.costs].concat();
        let h = Header::new(shape)
            .with_task(0)
            .with_iteration(k)
            .with_sample(s as u32);
        let sl = smtgps_wire::split_trajectory(&p, shape).unwrap();
        // Duplicates and an older iteration are ignored.
        core.on_trajectory(&h, &sl);
        core.on_trajectory(&h, &sl);
    }
    assert_eq!(core.have(), config.ilqr().samples);
    let Poll::Train(id, mut learner, data, _) = core.poll() else {
        panic!("should train");
    };
    assert_eq!(id, (0, k));
    assert_eq!(data.len(), r.samples.len() * shape.t);
    assert!(data.targets.iter().all(|u| u.abs() <= 2.0));
    let report = learner.train_task(&data);
    let n = data.len();
    let Poll::Publish(t) = core.finish(id, *learner, n, report) else {
        panic!("should publish");
    };
    // The policy payload is θ, then the input normalisation (scale, bias), then the variance.
    let inputs = config.policy().features.dim(shape.dx);
    assert_eq!(t.fisher.len(), t.policy.len() - 2 * inputs - shape.du);
    assert_eq!(t.training.map(|(points, _)| points), Some(n));
    core.on_control(&go);
    assert!(matches!(core.poll(), Poll::Publish(t2) if t2 == t));
    // Restarted from that state, a learner publishes the same policy, trained on nothing in
    // this process (its log says restored, not "0 points, loss NaN").
    let saved = core.learner.clone().unwrap();
    let mut restarted = Learner::new(&config).unwrap();
    let Poll::Publish(r) = restarted.resume(saved, 0) else {
        panic!("a resumed learner publishes its checkpoint");
    };
    assert_eq!((r.id, &r.policy, r.training), ((0, 0), &t.policy, None));
}
