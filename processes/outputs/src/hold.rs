//! The hold test after the last task: the global policy alone, rolled out noiselessly from each
//! of `[pipeline] hold_starts`, holds when every state of the horizon passes the environment's
//! success test (the pendulum: started at rest 0.02π from upright, it stays within 0.1π).
//!
//! It runs in-process on the last checkpoint the learner wrote (`learner-after-taskN.bin`),
//! so it needs no protocol of its own and reads exactly the policy the run ends with.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use smtgps_process::ProcessError;
use smtgps_shared::config::Config;
use smtgps_shared::local::trajectory::rollout_actor;
use smtgps_shared::method::experiment::{make_cost, make_env};
use smtgps_shared::policy::{GlobalPolicy, PolicyLearner};

/// One start of the hold test.
#[derive(Debug, Clone, PartialEq)]
pub struct Hold {
    /// The start, in `env.conditions`' units.
    pub start: [f64; 2],
    /// The largest goal error over the horizon.
    pub max_goal_error: f64,
    /// The final goal error.
    pub final_goal_error: f64,
    /// Every state passed the success test.
    pub held: bool,
}

/// The run's last checkpoint (`learner-after-taskN.bin`, the highest N of `tasks`), if any.
pub fn last_checkpoint(dir: &Path, tasks: usize) -> Option<PathBuf> {
    (1..=tasks)
        .rev()
        .map(|n| dir.join(format!("learner-after-task{n}.bin")))
        .find(|p| p.is_file())
}

/// Runs the hold test of `config` on the policy of `checkpoint`.
pub fn hold_test(config: &Config, checkpoint: &Path) -> Result<Vec<Hold>, ProcessError> {
    let learner = PolicyLearner::load(checkpoint, None).map_err(|e| {
        ProcessError::StageFailed(format!(
            "hold test: checkpoint {}: {e}",
            checkpoint.display()
        ))
    })?;
    let mut policy = learner.policy();
    config
        .pipeline()
        .hold_starts
        .iter()
        .map(|start| hold_from(config, &mut policy, *start))
        .collect()
}

/// The noiseless rollout of `policy` from `start`, judged state by state.
fn hold_from(
    config: &Config,
    policy: &mut GlobalPolicy,
    start: [f64; 2],
) -> Result<Hold, ProcessError> {
    let failed = |e: String| ProcessError::StageFailed(format!("hold test from {start:?}: {e}"));
    let mut env = make_env(config).map_err(|e| failed(e.to_string()))?;
    let condition = config.condition_vector(start);
    let cost = make_cost(config, &condition);
    let tr = rollout_actor(env.as_mut(), &condition, policy, None, cost.as_ref())
        .map_err(|e| failed(e.to_string()))?;
    let dx = tr.shape.dx;
    let states = || tr.xs.chunks_exact(dx);
    let max_goal_error = states().map(|x| env.goal_error(x)).fold(0.0, f64::max);
    let final_goal_error = states().last().map_or(f64::NAN, |x| env.goal_error(x));
    Ok(Hold {
        start,
        max_goal_error,
        final_goal_error,
        held: states().all(|x| env.is_success(x)),
    })
}

/// The hold test's section of `results.md`.
pub fn hold_md(holds: &[Hold]) -> String {
    let mut s = String::from(
        "\n## Hold test (the global policy alone after the last task, noiseless)\n\n\
         It holds when every state of the horizon passes the success test.\n\n\
         | start | max goal error | final goal error | holds |\n|---|---|---|---|\n",
    );
    for h in holds {
        let _ = writeln!(
            s,
            "| {:?} | {:.4} | {:.4} | {} |",
            h.start,
            h.max_goal_error,
            h.final_goal_error,
            if h.held { "yes" } else { "no" }
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_section_lists_each_start() {
        let md = hold_md(&[
            Hold {
                start: [0.02, 0.0],
                max_goal_error: 0.0628,
                final_goal_error: 0.001,
                held: true,
            },
            Hold {
                start: [-0.02, 0.0],
                max_goal_error: 3.0,
                final_goal_error: 3.1,
                held: false,
            },
        ]);
        assert!(
            md.contains("| [0.02, 0.0] | 0.0628 | 0.0010 | yes |"),
            "{md}"
        );
        assert!(
            md.contains("| [-0.02, 0.0] | 3.0000 | 3.1000 | no |"),
            "{md}"
        );
    }

    #[test]
    fn a_policy_that_does_nothing_lets_the_pendulum_fall() {
        let config =
            Config::load(Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/pendulum.toml"))
                .unwrap();
        let mut learner = PolicyLearner::new(2, 1, config.policy().clone()).unwrap();
        let zeros = vec![0.0; learner.theta().len()];
        learner.set_theta(&zeros).unwrap();
        let dir = std::env::temp_dir().join(format!("smtgps-hold-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("learner-after-task4.bin");
        learner.save(&file).unwrap();
        assert_eq!(last_checkpoint(&dir, 4), Some(file.clone()));
        assert_eq!(last_checkpoint(&dir, 3), None);
        let holds = hold_test(&config, &file).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
        assert_eq!(holds.len(), 2);
        for h in &holds {
            // Zero torque from rest at ±0.02π: gravity takes it down past 0.1π, to the bottom.
            assert!(!h.held, "{h:?}");
            assert!(h.max_goal_error > 0.5 * std::f64::consts::PI, "{h:?}");
            // It starts at 0.02π: the first state passes.
            assert!(h.max_goal_error >= 0.02 * std::f64::consts::PI);
        }
    }
}
