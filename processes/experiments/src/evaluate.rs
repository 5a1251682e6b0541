//! The global policy of a checkpoint (`learner-after-taskN.bin`) alone at test positions:
//! one noiseless rollout per position, in-process, the positions split over a few threads (each
//! with its own environment). A noiseless rollout depends on nothing but the policy and the
//! position, so the split does not change a number.

use std::path::Path;

use anyhow::Context;
use smtgps_shared::config::Config;
use smtgps_shared::local::trajectory::rollout_actor;
use smtgps_shared::method::experiment::{make_cost, make_env};
use smtgps_shared::policy::PolicyLearner;

use crate::positions::Position;

/// The outcome at one position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Outcome {
    /// The environment's goal error at T (the peg: ‖points − targets‖, m).
    pub distance: f64,
    /// The rollout's cost under the config's cost (eq. 19 for the peg), summed over T.
    pub cost: f64,
    /// The environment's success test at T.
    pub success: bool,
}

/// The outcomes at the positions of `group`.
pub fn in_group<'a>(
    positions: &[Position],
    outcomes: &'a [Outcome],
    group: usize,
) -> Vec<&'a Outcome> {
    positions
        .iter()
        .zip(outcomes)
        .filter(|(p, _)| p.group == group)
        .map(|(_, o)| o)
        .collect()
}

/// The share of `outcomes` that succeed (0 for none).
pub fn success_rate(outcomes: &[&Outcome]) -> f64 {
    outcomes.iter().filter(|o| o.success).count() as f64 / outcomes.len().max(1) as f64
}

/// Rolls the policy of `checkpoint` out from every position, on `threads` threads (≥ 1).
pub fn evaluate(
    config: &Config,
    checkpoint: &Path,
    positions: &[Position],
    threads: usize,
) -> anyhow::Result<Vec<Outcome>> {
    let learner = PolicyLearner::load(checkpoint, None)
        .with_context(|| format!("checkpoint {}", checkpoint.display()))?;
    let chunk = positions.len().div_ceil(threads.max(1)).max(1);
    std::thread::scope(|s| {
        let handles: Vec<_> = positions
            .chunks(chunk)
            .map(|part| {
                let mut policy = learner.policy();
                s.spawn(move || -> anyhow::Result<Vec<Outcome>> {
                    let mut env = make_env(config)?;
                    part.iter()
                        .map(|p| {
                            let condition = config.condition_vector(p.offset);
                            let cost = make_cost(config, &condition);
                            let tr = rollout_actor(
                                env.as_mut(),
                                &condition,
                                &mut policy,
                                None,
                                cost.as_ref(),
                            )
                            .with_context(|| format!("rollout at {:?}", p.offset))?;
                            let x = tr.final_state();
                            Ok(Outcome {
                                distance: env.goal_error(x),
                                cost: tr.total_cost(),
                                success: env.is_success(x),
                            })
                        })
                        .collect()
                })
            })
            .collect();
        let mut out = Vec::with_capacity(positions.len());
        for h in handles {
            out.extend(
                h.join()
                    .map_err(|_| anyhow::anyhow!("an evaluation thread panicked"))??,
            );
        }
        Ok(out)
    })
}
