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
    /// The last write of `mdgps.csv` that failed, if it did.
    failed: Option<String>,
}

/// A step multiplier, or nothing where the driver does not know it.
fn mult(v: f64, digits: usize) -> String {
    if v.is_finite() {
        format!("{v:.digits$}")
    } else {
        String::new()
    }
}

/// The first line of `mdgps.csv`.
const HEADER: &str =
    "iteration,condition,mean_cost,successes,samples,policy_final_error,policy_success,step_mult\n";

/// How many iterations `mdgps.csv`'s `text` holds whole, from iteration 0 on: each with the
/// rows of all `units` conditions, in order. Err says what is wrong with the file.
pub fn completed_iterations(text: &str, units: usize) -> Result<usize, String> {
    let Some(rows) = text.strip_prefix(HEADER) else {
        return Err("its first line is not this build's mdgps.csv header".into());
    };
    let mut seen = 0usize;
    for (i, line) in rows.lines().enumerate() {
        let mut fields = line.split(',');
        let number = |f: Option<&str>| f.and_then(|v| v.parse::<usize>().ok());
        let (k, m) = (number(fields.next()), number(fields.next()));
        if (k, m) != (Some(i / units.max(1)), Some(i % units.max(1))) || units == 0 {
            return Err(format!(
                "row {} is {line:?}; iteration {} condition {} was expected there",
                i + 2,
                i / units.max(1),
                i % units.max(1)
            ));
        }
        seen = i + 1;
    }
    Ok(seen / units.max(1))
}

impl MdgpsLog {
    /// Into `dir`, N = `samples` per iteration; its clock starts now.
    pub fn new(dir: &Path, samples: usize) -> Self {
        MdgpsLog {
            dir: dir.to_path_buf(),
            samples,
            start: Instant::now(),
            csv: String::from(HEADER),
            last: Vec::new(),
            failed: None,
        }
    }

    /// A resumed run's log in `dir`: `mdgps.csv`'s rows of its first `done` iterations over
    /// `units` conditions are kept (the rest, of an iteration cut short, are dropped and made
    /// again); its clock starts now.
    pub fn resumed(dir: &Path, samples: usize, units: usize, done: usize) -> Result<Self, String> {
        let path = dir.join("mdgps.csv");
        let text =
            std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        let whole =
            completed_iterations(&text, units).map_err(|e| format!("{}: {e}", path.display()))?;
        if whole < done {
            return Err(format!(
                "{}: holds {whole} whole iterations, the run resumes after {done}",
                path.display()
            ));
        }
        let mut log = MdgpsLog::new(dir, samples);
        for line in text.lines().skip(1).take(done * units) {
            log.csv.push_str(line);
            log.csv.push('\n');
        }
        Ok(log)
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
        // Whole or absent after a kill: a resumed run reads it.
        let path = self.dir.join("mdgps.csv");
        self.failed = smtgps_shared::durable::write_durably(&path, self.csv.as_bytes())
            .err()
            .map(|e| format!("{}: {e}", path.display()));
        self.last = r.conditions.clone();
        line
    }

    /// Why the last write of `mdgps.csv` failed, if it did.
    pub fn write_error(&self) -> Option<&str> {
        self.failed.as_deref()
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn whole_iterations_are_counted_and_a_foreign_file_is_refused() {
        let row = |k: usize, m: usize| format!("{k},{m},1.000000,2,10,0.500000,no,\n");
        let mut text = HEADER.to_string();
        assert_eq!(completed_iterations(&text, 2), Ok(0));
        for (k, m) in [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0)] {
            text.push_str(&row(k, m));
        }
        // Iteration 2 has one of its two rows: two whole iterations.
        assert_eq!(completed_iterations(&text, 2), Ok(2));
        assert_eq!(completed_iterations(&text, 1).map_err(|_| ()), Err(()));
        let out_of_order = format!("{HEADER}{}{}", row(0, 1), row(0, 0));
        let e = completed_iterations(&out_of_order, 2).unwrap_err();
        assert!(e.contains("row 2") && e.contains("condition 0"), "{e}");
        assert!(completed_iterations("iteration,task\n", 2).is_err());

        // A resumed log keeps the whole iterations asked for and writes on after them.
        let dir = std::env::temp_dir().join(format!("smtgps-mdgps-log-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("mdgps.csv"), &text).unwrap();
        assert!(
            MdgpsLog::resumed(&dir, 10, 2, 3).is_err(),
            "only 2 are whole"
        );
        let mut log = MdgpsLog::resumed(&dir, 10, 2, 1).unwrap();
        let report = |c| ConditionReport {
            condition: c,
            mean_cost: 1.0,
            successes: 2,
            policy_error: 0.5,
            policy_success: false,
            step_mult: f64::NAN,
        };
        log.observe(&IterationReport {
            iteration: 1,
            conditions: vec![report(0), report(1)],
        });
        let written = std::fs::read_to_string(dir.join("mdgps.csv")).unwrap();
        assert_eq!(
            written,
            text.lines()
                .take(5)
                .map(|l| format!("{l}\n"))
                .collect::<String>()
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_failed_write_of_mdgps_csv_is_kept_for_the_driver() {
        let dir = std::env::temp_dir().join(format!("smtgps-no-such-dir-{}", std::process::id()));
        let mut log = MdgpsLog::new(&dir.join("missing"), 10);
        assert!(log.write_error().is_none());
        log.observe(&IterationReport {
            iteration: 0,
            conditions: Vec::new(),
        });
        let e = log.write_error().expect("the directory is missing");
        assert!(e.contains("mdgps.csv"), "{e}");
    }
}
