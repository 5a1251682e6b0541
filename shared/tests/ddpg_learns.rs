//! DDPG learns (issue 12): within a fixed budget of environment steps, the library's `train`
//! raises the deterministic actor's mean return on gymnasium's Pendulum-v1 protocol (random
//! starts, 200-step episodes, Σ −(wrap(θ)² + 0.1 θ̇² + 0.001 u²)) by a set margin over the
//! untrained actor's.

use std::path::Path;

use smtgps_shared::baseline::ddpg::{DdpgExperiment, Starts, train};

/// The shipped `configs/pendulum-ddpg.toml` at a test's size: one task, training episodes from
/// gymnasium's random starts, [64, 64] networks, batch 64, 1000 random steps then learning,
/// `steps` environment steps in all, 10 random-start evaluation episodes, seed 1.
fn small_experiment(steps: usize) -> DdpgExperiment {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/pendulum-ddpg.toml");
    let mut exp = DdpgExperiment::load(&path).expect("shipped DDPG config");
    exp.run.task_order = vec![0];
    let c = &mut exp.ddpg;
    c.actor_hidden = vec![64, 64];
    c.critic_hidden = vec![64, 64];
    c.batch_size = 64;
    c.buffer_size = steps;
    c.learning_starts = 1000;
    c.steps_per_task = steps;
    c.starts = Starts::Random;
    c.eval_episodes = 10;
    c.seed = 1;
    exp
}

/// The mean return of the random-start evaluation `train` runs after the (only) task.
fn evaluated_return(exp: &DdpgExperiment) -> f64 {
    let mut mean = None;
    train(exp, |_| {}, |_, r| mean = Some(r.mean)).expect("DDPG trains");
    mean.expect("one task evaluated")
}

/// 5000 environment steps (25 episodes; about 4000 updates after 1000 random steps) raise the
/// actor's mean return over the 10 evaluation episodes by at least 800. The untrained actor
/// is measured by the same run with learning never starting (`learning_starts` past the
/// budget): the same initial weights (the agent is drawn first from the seed) and the same
/// evaluation starts (seeded apart from training). Measured (seed 1): −1663.5 untrained,
/// −393.6 trained, +1270 (seeds 2–5: +1548, +1376, +1211, +1293); 4000 steps gave only +776
/// on seed 2. 1–3 s in release.
#[test]
fn ddpg_raises_the_pendulum_return_by_a_margin_within_5000_steps() {
    const STEPS: usize = 5000;
    const MARGIN: f64 = 800.0;
    let trained = small_experiment(STEPS);
    let mut untrained = trained.clone();
    untrained.ddpg.learning_starts = STEPS + 1;
    let before = evaluated_return(&untrained);
    let after = evaluated_return(&trained);
    // Pendulum-v1's returns are ≤ 0; untrained actors measured −1570 to −1730 (seeds 1–5).
    assert!(
        before < -1000.0,
        "the untrained actor already scores {before:.1}"
    );
    assert!(
        after - before >= MARGIN,
        "return {before:.1} → {after:.1} in {STEPS} steps: +{:.1}, expected ≥ +{MARGIN}",
        after - before
    );
}
