//! What an MDGPS run writes, whichever driver ran it (`smtgps mdgps` in one process, or
//! `smtgps run` through the workers under `[policy] mode = "mdgps"`): `mdgps.csv` rewritten after
//! each iteration, a progress line per iteration, and `results.md` at the end.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use smtgps_shared::config::Config;
use smtgps_shared::method::mdgps::{ConditionReport, IterationReport, MdgpsOptions};

/// The log of one MDGPS run.
#[derive(Debug)]
pub struct MdgpsLog {
    dir: PathBuf,
    samples: usize,
    start: Instant,
    csv: String,
    last: Vec<ConditionReport>,
}

/// A step multiplier, or nothing where the driver does not know it.
fn mult(v: f64, digits: usize) -> String {
    if v.is_finite() {
        format!("{v:.digits$}")
    } else {
        String::new()
    }
}

impl MdgpsLog {
    /// Into `dir`, N = `samples` per iteration; its clock starts now.
    pub fn new(dir: &Path, samples: usize) -> Self {
        MdgpsLog {
            dir: dir.to_path_buf(),
            samples,
            start: Instant::now(),
            csv: String::from(
                "iteration,condition,mean_cost,successes,samples,policy_final_error,policy_success,step_mult\n",
            ),
            last: Vec::new(),
        }
    }

    /// One iteration: its rows of `mdgps.csv` (the file rewritten); returns its progress line.
    pub fn observe(&mut self, r: &IterationReport) -> String {
        let samples = self.samples;
        for c in &r.conditions {
            let _ = writeln!(
                self.csv,
                "{},{},{:.6},{},{samples},{:.6},{},{}",
                r.iteration,
                c.condition,
                c.mean_cost,
                c.successes,
                c.policy_error,
                if c.policy_success { "yes" } else { "no" },
                mult(c.step_mult, 4)
            );
        }
        let ok = r.conditions.iter().filter(|c| c.policy_success).count();
        let line = format!(
            "mdgps iteration {} ({:.0} s): local successes {:?} of {samples}; the policy alone succeeds on {ok} of {}",
            r.iteration,
            self.start.elapsed().as_secs_f64(),
            r.conditions.iter().map(|c| c.successes).collect::<Vec<_>>(),
            r.conditions.len()
        );
        let _ = std::fs::write(self.dir.join("mdgps.csv"), &self.csv);
        self.last = r.conditions.clone();
        line
    }

    /// Every condition after the last iteration.
    pub fn last(&self) -> &[ConditionReport] {
        &self.last
    }

    /// Seconds since the log began.
    pub fn seconds(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }

    /// `results.md`: the run's settings and the policy alone on each condition after the last
    /// iteration.
    pub fn write_summary(&self, config: &Config, options: &MdgpsOptions) -> std::io::Result<()> {
        let samples = self.samples;
        let mut md = format!(
            "# smtgps MDGPS baseline\n\nSeed {}, conditions {:?} trained together, {} iterations of {} samples each, {} Adam steps per S-step, {:.1} s.\n\
             The policy alone after the last iteration (noiseless):\n\n| condition | final goal error | success | local successes | step multiplier |\n|---|---|---|---|---|\n",
            config.run().seed,
            config.run().task_order,
            options.iterations,
            samples,
            options.policy_steps,
            self.seconds(),
        );
        for c in &self.last {
            let _ = writeln!(
                md,
                "| {} | {:.4} | {} | {}/{samples} | {} |",
                c.condition,
                c.policy_error,
                if c.policy_success { "yes" } else { "no" },
                c.successes,
                mult(c.step_mult, 2)
            );
        }
        std::fs::write(self.dir.join("results.md"), md)
    }
}
