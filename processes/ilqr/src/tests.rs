//! Unit tests of the library, in-process.

use super::*;
use smtgps_shared::local::rollout::sample_rollout;
use smtgps_shared::model::dynamics::{GmmPrior, fit_dynamics};
use smtgps_wire::{split_dynamics, split_trajectory};
use std::path::Path;

#[test]
fn one_step_equals_the_single_process_step_and_repeats_republish() {
    let config =
        Config::load(Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/pendulum.toml"))
            .unwrap();
    let mut opt = Optimiser::new(config.clone()).unwrap();
    let shape = opt.shape();
    let init = match opt.on_task(0, 1, &mut || {}).unwrap() {
        Step::Controller((0, 0), c) => c.clone(),
        other => panic!("{other:?}"),
    };
    let mut env = make_env(&config).unwrap();
    let cond = config.conditions()[1].clone();
    let cost = make_cost(&config, &cond);
    let n = config.ilqr().samples;
    let mut noise = Vec::new();
    let samples: Vec<_> = (0..n)
        .map(|s| {
            let id = RolloutId {
                run_seed: 1,
                task: 0,
                iteration: 0,
                sample: s as u64,
            };
            sample_rollout(
                &mut TaskEnv {
                    env: env.as_mut(),
                    condition: &cond,
                    cost: cost.as_ref(),
                },
                &init,
                2.0,
                id,
                &mut noise,
            )
            .unwrap()
        })
        .collect();
    let (mut xs, mut us) = (Vec::new(), Vec::new());
    for s in &samples {
        xs.extend_from_slice(&s.xs);
        us.extend_from_slice(&s.us);
    }
    let mut prior = GmmPrior::new(config.dynamics().prior_options(), 1);
    let dynamics = fit_dynamics(
        &xs,
        &us,
        shape,
        n,
        &mut prior,
        &config.dynamics().fit_options(),
    )
    .unwrap();
    // The single-process loop's step (`solve_condition` calls the same `c_step`).
    let views: Vec<(&[f64], &[f64])> = samples.iter().map(|s| (&s.xs[..], &s.us[..])).collect();
    let ids = RolloutId {
        run_seed: 1,
        task: 0,
        iteration: 0,
        sample: 0,
    };
    let want = c_step(
        &mut TaskEnv {
            env: env.as_mut(),
            condition: &cond,
            cost: cost.as_ref(),
        },
        &dynamics,
        &views,
        &init,
        config.ilqr().initial_eta,
        config.ilqr(),
        ids,
    )
    .unwrap()
    .controller;
    let dpayload: Vec<f64> = [
        &dynamics.fm[..],
        &dynamics.fv,
        &dynamics.dynsig,
        &dynamics.x0mu,
        &dynamics.x0sigma,
    ]
    .concat();
    let dslices = split_dynamics(&dpayload, shape).unwrap();
    assert!(matches!(
        opt.on_dynamics((0, 0), &dslices, &mut 0, &mut || {}),
        Step::NotReady
    ));
    for (s, tr) in samples.iter().enumerate().rev() {
        let p: Vec<f64> = [&tr.xs[..], &tr.us, &tr.costs].concat();
        let h = Header::new(shape)
            .with_task(0)
            .with_iteration(0)
            .with_sample(s as u32);
        opt.on_trajectory(&h, &split_trajectory(&p, shape).unwrap());
    }
    assert!(opt.ready_for((0, 0)));
    match opt.on_dynamics((0, 0), &dslices, &mut 0, &mut || {}) {
        Step::Controller((0, 1), c) => assert_eq!(c, &want),
        other => panic!("{other:?}"),
    }
    match opt.on_dynamics((0, 0), &dslices, &mut 0, &mut || {}) {
        Step::Controller((0, 1), c) => assert_eq!(c, &want),
        other => panic!("{other:?}"),
    }
    // A repeated assignment re-publishes the latest controller; a new task starts over.
    assert!(matches!(
        opt.on_task(0, 1, &mut || {}).unwrap(),
        Step::Controller((0, 1), _)
    ));
    assert!(matches!(
        opt.on_task(1, 2, &mut || {}).unwrap(),
        Step::Controller((1, 0), _)
    ));
}
