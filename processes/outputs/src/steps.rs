//! Environment steps per task and phase (docs/design.md §4, "every environment step counted"):
//! the rollouts the samplers ran, counted here from the trajectories that arrive (T − 1 steps
//! each), and the workers' own rollouts, which each worker appends to its ledger
//! `task-steps-<role>-<instance>.tsv` (`task<TAB>iteration<TAB>phase<TAB>steps` lines) before
//! it publishes the result they were taken for. So when a task's row is written, everything
//! spent on it is on record.
//!
//! These are the method's counts: each rollout (task, iteration, sample, kind) and each
//! worker's stage (task, iteration, phase) counts once, so they are the same whatever the
//! sampler count, a lost or slow rollout run twice, or a worker killed and its stage redone,
//! and `results.csv` stays identical under faults. What an execution spent in all, the reruns
//! included, are the workers' totals at exit (`steps-*.txt`, timings.md): in an undisturbed run
//! the two agree.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use smtgps_process::{PHASE_RELABEL, PHASE_SEARCH, PHASE_STEP_SELECTION};
use smtgps_wire::{FLAG_EVALUATION, FLAG_GLOBAL_POLICY};

/// One task's environment steps, by phase.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TaskSteps {
    /// The optimiser's search before the local loop (the cross-entropy method on the
    /// simulator, or the learned-model teacher's rollouts), its retries included.
    pub search: u64,
    /// The optimiser's step selection (best-eta's evaluation rollouts).
    pub selection: u64,
    /// The local controllers' samples and noiseless checks (and MDGPS's policy samples).
    pub samples: u64,
    /// The extra rollouts of the successful controller for D_m.
    pub dm: u64,
    /// The learner's relabelling rollouts.
    pub relabel: u64,
    /// The global policy's evaluation after this task (results only; not learning).
    pub evaluation: u64,
}

impl TaskSteps {
    /// Every phase that learning spends (all but the evaluation).
    pub fn learning(&self) -> u64 {
        self.search + self.selection + self.samples + self.dm + self.relabel
    }

    fn add(&mut self, other: &TaskSteps) {
        self.search += other.search;
        self.selection += other.selection;
        self.samples += other.samples;
        self.dm += other.dm;
        self.relabel += other.relabel;
        self.evaluation += other.evaluation;
    }
}

/// The samplers' steps the supervisor has seen, per task, and the rollouts counted.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SampledSteps {
    steps: BTreeMap<u32, TaskSteps>,
    seen: BTreeSet<(u32, u32, u32, u32)>,
}

impl SampledSteps {
    /// Counts one arrived trajectory of `t_len` states (T − 1 steps), once per identity
    /// (task, iteration, sample, flags): its task, sample and flags say its phase. `samples`
    /// is N, the C-step's samples per iteration: a local rollout with a higher index is one of
    /// D_m's extra rollouts.
    pub fn count(
        &mut self,
        (task, iteration, sample, flags): (u32, u32, u32, u32),
        samples: u32,
        t_len: usize,
    ) {
        if !self.seen.insert((task, iteration, sample, flags)) {
            return;
        }
        let steps = t_len.saturating_sub(1) as u64;
        let e = self.steps.entry(task).or_default();
        if flags & FLAG_GLOBAL_POLICY != 0 && flags & FLAG_EVALUATION != 0 {
            e.evaluation += steps;
        } else if flags & FLAG_GLOBAL_POLICY == 0
            && flags & FLAG_EVALUATION == 0
            && sample >= samples
        {
            e.dm += steps;
        } else {
            e.samples += steps;
        }
    }

    /// Task `task`'s steps: these and the workers' ledgers in `dir`.
    pub fn task(&self, dir: &Path, task: u32) -> TaskSteps {
        self.all(dir).remove(&task).unwrap_or_default()
    }

    /// Every task's steps so far (these and the workers' ledgers in `dir`), by task.
    pub fn all(&self, dir: &Path) -> BTreeMap<u32, TaskSteps> {
        let mut out = read_ledgers(dir);
        for (task, s) in &self.steps {
            out.entry(*task).or_default().add(s);
        }
        out
    }
}

/// The workers' ledgers in `dir`, summed per task over their stages (task, iteration, phase),
/// each counted once (the last line of a stage redone after a restart). Lines that do not
/// parse (a worker killed in the middle of a line) are skipped.
pub fn read_ledgers(dir: &Path) -> BTreeMap<u32, TaskSteps> {
    let mut stages: BTreeMap<(String, u32, u32, String), u64> = BTreeMap::new();
    let Ok(entries) = std::fs::read_dir(dir) else {
        return BTreeMap::new();
    };
    for e in entries.flatten() {
        let name = e.file_name();
        let Some(name) = name.to_str() else { continue };
        let Some(who) = name
            .strip_prefix("task-steps-")
            .and_then(|n| n.strip_suffix(".tsv"))
        else {
            continue;
        };
        let Ok(text) = std::fs::read_to_string(e.path()) else {
            continue;
        };
        for line in text.lines() {
            let f: Vec<&str> = line.split('\t').collect();
            let [task, iteration, phase, n] = f[..] else {
                continue;
            };
            let (Ok(task), Ok(iteration), Ok(n)) = (
                task.parse::<u32>(),
                iteration.parse::<u32>(),
                n.parse::<u64>(),
            ) else {
                continue;
            };
            stages.insert((who.to_string(), task, iteration, phase.to_string()), n);
        }
    }
    let mut out: BTreeMap<u32, TaskSteps> = BTreeMap::new();
    for ((_, task, _, phase), n) in stages {
        let s = out.entry(task).or_default();
        match phase.as_str() {
            PHASE_SEARCH => s.search += n,
            PHASE_STEP_SELECTION => s.selection += n,
            PHASE_RELABEL => s.relabel += n,
            _ => {}
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use smtgps_wire::FLAG_NOISELESS;

    /// Each kind of rollout lands in its phase, T − 1 steps each, once per identity; the
    /// ledgers' stages add to them by task, once each; a torn last line is skipped.
    #[test]
    fn rollouts_and_ledgers_are_counted_by_task_and_phase_once_each() {
        let mut s = SampledSteps::default();
        for sample in 0..12 {
            s.count((0, 4, sample, 0), 10, 100); // 10 C-step samples, 2 for D_m
        }
        s.count((0, 4, 7, 0), 10, 100); // a slow sample run twice
        s.count((0, 3, 7, 0), 10, 100); // the same sample of the iteration before
        s.count((0, 4, 0, FLAG_EVALUATION | FLAG_NOISELESS), 10, 100); // the noiseless check
        s.count((0, 0, 3, FLAG_GLOBAL_POLICY | FLAG_EVALUATION), 10, 100); // an evaluation
        s.count((1, 0, 0, FLAG_GLOBAL_POLICY), 10, 100); // an MDGPS policy sample
        let dir = std::env::temp_dir().join(format!("smtgps-steps-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(
            dir.join("task-steps-ilqr-0.tsv"),
            "0\t0\tsearch\t594\n0\t1\tstep-selection\t297\n0\t2\tstep-selection\t198\n\
             1\t0\tsearch\t99\n0\t0\tsear",
        )
        .unwrap();
        // Task 0's training redone after a restart: counted once.
        std::fs::write(
            dir.join("task-steps-ewc-learner-0.tsv"),
            "0\t4\trelabelling\t198\n0\t4\trelabelling\t198\n",
        )
        .unwrap();
        std::fs::write(dir.join("steps-ilqr-0.txt"), "search\t1000\n").unwrap();
        let t0 = s.task(&dir, 0);
        assert_eq!(
            t0,
            TaskSteps {
                search: 594,
                selection: 495,
                samples: 12 * 99,
                dm: 2 * 99,
                relabel: 198,
                evaluation: 99,
            }
        );
        assert_eq!(t0.learning(), 594 + 495 + 14 * 99 + 198);
        let all = s.all(&dir);
        assert_eq!(all[&0], t0);
        assert_eq!(
            all[&1],
            TaskSteps {
                search: 99,
                samples: 99,
                ..TaskSteps::default()
            }
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
