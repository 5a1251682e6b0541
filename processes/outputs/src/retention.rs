//! The retention matrix of a sequential run (docs/design.md §7): after each task j, which of
//! tasks 1..j the global policy alone succeeds on, and the continual-learning scores over it.
//!
//! With R_{j,i} = 1 when the policy trained after task j succeeds on task i (its noiseless
//! rollout passes the hold test), over T tasks:
//! - ACC = (1/T) Σ_i R_{T,i}, the mean success after the last task;
//! - BWT = (1/(T−1)) Σ_{i<T} (R_{T,i} − R_{i,i}), backward transfer (Lopez-Paz & Ranzato 2017,
//!   GEM): negative when tasks are forgotten, positive when later tasks repair earlier ones;
//! - the lower triangle's successes, Σ_{i≤j} R_{j,i} of T(T+1)/2.
//!
//! Every failing entry gets a cause: (a) the task's local controller failed, so its D_m is
//! poor; (b) imitation, the policy never succeeded on the task since it was learned though its
//! teacher did; (c) forgetting, it succeeded on the task after some earlier row and fails now.

use std::fmt::Write as _;

use crate::results::TaskResult;

/// Why an entry of the matrix fails.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cause {
    /// (a) The task's local controller failed.
    Teacher,
    /// (b) The policy has not succeeded on the task since it was learned; its teacher did.
    Imitation,
    /// (c) The policy succeeded on the task after an earlier row and fails now.
    Forgetting,
}

impl Cause {
    /// The letter and a word.
    pub fn label(self) -> &'static str {
        match self {
            Cause::Teacher => "(a) teacher",
            Cause::Imitation => "(b) imitation",
            Cause::Forgetting => "(c) forgetting",
        }
    }
}

/// R_{j,i} over the rows of a run, and whether each task's local controller succeeded.
#[derive(Debug, Clone, PartialEq)]
pub struct Retention {
    /// `success[j][i]` for i ≤ j: after task j, task i passes the hold test (a task missing from
    /// row j's evaluations counts as a failure).
    pub success: Vec<Vec<bool>>,
    /// Whether task i's local controller succeeded.
    pub solved: Vec<bool>,
}

impl Retention {
    /// The matrix of `rows` (one per task, in arrival order).
    pub fn of(rows: &[TaskResult]) -> Self {
        let success = rows
            .iter()
            .enumerate()
            .map(|(j, r)| {
                (0..=j)
                    .map(|i| r.global.iter().any(|e| e.task == i && e.held))
                    .collect()
            })
            .collect();
        Self {
            success,
            solved: rows.iter().map(|r| r.solved).collect(),
        }
    }

    /// The matrix of the finished run in `dir` (its `results.csv`); the error names the file.
    pub fn load(dir: &std::path::Path) -> Result<Self, String> {
        let path = dir.join("results.csv");
        let text = std::fs::read_to_string(&path).map_err(|e| {
            format!(
                "{}: {e} (is {} a finished run directory?)",
                path.display(),
                dir.display()
            )
        })?;
        let rows = crate::results::parse_results_csv(&text)
            .map_err(|e| format!("{}: {e}", path.display()))?;
        Ok(Self::of(&rows))
    }

    /// T, the tasks so far.
    pub fn tasks(&self) -> usize {
        self.success.len()
    }

    /// ACC: the mean success after the last task (`None` before any task).
    pub fn acc(&self) -> Option<f64> {
        let last = self.success.last()?;
        Some(last.iter().filter(|s| **s).count() as f64 / last.len() as f64)
    }

    /// BWT: the mean change of task i's success from right after task i to after the last
    /// task, over i < T (`None` with fewer than two tasks).
    pub fn bwt(&self) -> Option<f64> {
        let t = self.tasks();
        if t < 2 {
            return None;
        }
        let last = &self.success[t - 1];
        let sum: f64 = (0..t - 1)
            .map(|i| f64::from(u8::from(last[i])) - f64::from(u8::from(self.success[i][i])))
            .sum();
        Some(sum / (t - 1) as f64)
    }

    /// The lower triangle's successes and its size T(T+1)/2.
    pub fn lower_triangle(&self) -> (usize, usize) {
        let ok = self.success.iter().flatten().filter(|s| **s).count();
        let t = self.tasks();
        (ok, t * (t + 1) / 2)
    }

    /// Tasks whose local controller failed.
    pub fn local_failures(&self) -> usize {
        self.solved.iter().filter(|s| !**s).count()
    }

    /// The cause of entry (after task `j`, task `i`), `None` where it succeeds.
    pub fn cause(&self, j: usize, i: usize) -> Option<Cause> {
        if self.success[j][i] {
            return None;
        }
        if !self.solved[i] {
            Some(Cause::Teacher)
        } else if (i..j).any(|k| self.success[k][i]) {
            Some(Cause::Forgetting)
        } else {
            Some(Cause::Imitation)
        }
    }

    /// Every failing entry (j, i, cause), row by row.
    pub fn failures(&self) -> Vec<(usize, usize, Cause)> {
        (0..self.tasks())
            .flat_map(|j| (0..=j).map(move |i| (j, i)))
            .filter_map(|(j, i)| self.cause(j, i).map(|c| (j, i, c)))
            .collect()
    }

    /// How many failing entries have each cause: (a), (b), (c).
    pub fn cause_counts(&self) -> [usize; 3] {
        let mut n = [0; 3];
        for (_, _, c) in self.failures() {
            n[c as usize] += 1;
        }
        n
    }

    /// Row j as letters, one per task 1..j: `Y` succeeds, `.` fails.
    pub fn row_letters(&self, j: usize) -> String {
        self.success[j]
            .iter()
            .map(|s| if *s { 'Y' } else { '.' })
            .collect()
    }

    /// The scores in one line: ACC, BWT, the lower triangle, the local controllers' failures
    /// and the failures' causes.
    pub fn scores_line(&self) -> String {
        let (ok, n) = self.lower_triangle();
        let [a, b, c] = self.cause_counts();
        format!(
            "ACC {}, BWT {}, lower triangle {ok}/{n}; local controllers failed on {} of {} tasks; failing entries: {a} (a) teacher, {b} (b) imitation, {c} (c) forgetting",
            self.acc().map_or("-".into(), |v| format!("{v:.2}")),
            self.bwt().map_or("-".into(), |v| format!("{v:+.2}")),
            self.local_failures(),
            self.tasks()
        )
    }

    /// The matrix and its scores as text for a terminal: one line per task.
    pub fn text(&self) -> String {
        let mut s =
            String::from("retention (after task j: tasks 1..j, Y = the policy alone holds):\n");
        for j in 0..self.tasks() {
            let ok = self.success[j].iter().filter(|s| **s).count();
            let teacher = if self.solved[j] {
                ""
            } else {
                "  (its local controller failed)"
            };
            let _ = writeln!(
                s,
                "  after task {:>2}: {:<w$} {ok}/{}{teacher}",
                j + 1,
                self.row_letters(j),
                j + 1,
                w = self.tasks()
            );
        }
        s.push_str("  ");
        s.push_str(&self.scores_line());
        s.push('\n');
        s
    }

    /// The matrix, its scores and each failure's cause as a markdown section.
    pub fn markdown(&self) -> String {
        let mut s = String::from(
            "\n## Retention\n\nAfter task j, the tasks 1..j on which the global policy alone (noiseless) passes the hold \
             test (Y) or not (.). ACC is the mean success after the last task; BWT the mean change of \
             task i's success from right after task i to after the last task (GEM); the causes: (a) the \
             task's local controller failed, (b) imitation (not yet succeeded since it was learned, its \
             teacher did), (c) forgetting (succeeded after an earlier task, fails now).\n\n\
             | after task | tasks 1..j | successes | local controller |\n|---|---|---|---|\n",
        );
        for j in 0..self.tasks() {
            let ok = self.success[j].iter().filter(|s| **s).count();
            let _ = writeln!(
                s,
                "| {} | `{}` | {ok}/{} | {} |",
                j + 1,
                self.row_letters(j),
                j + 1,
                if self.solved[j] { "solved" } else { "failed" }
            );
        }
        let _ = writeln!(s, "\n{}.", self.scores_line());
        let failures = self.failures();
        if !failures.is_empty() {
            s.push_str("\n| after task | task | cause |\n|---|---|---|\n");
            for (j, i, c) in failures {
                let _ = writeln!(s, "| {} | {} | {} |", j + 1, i + 1, c.label());
            }
        }
        s
    }
}

/// A markdown table of several runs' matrices (e.g. one per seed): per run its rows as letters,
/// ACC, BWT, the lower triangle and the causes; then the totals over the runs (mean ACC and
/// BWT, every lower triangle's entries, the runs whose whole triangle succeeds, and the runs
/// that end with every task).
pub fn table(runs: &[(String, Retention)]) -> String {
    let mut s = String::from(
        "| run | after each task (tasks 1..j, Y holds) | ACC | BWT | lower triangle | local failed | (a) | (b) | (c) |\n|---|---|---|---|---|---|---|---|---|\n",
    );
    let (mut ok, mut n, mut whole, mut ends) = (0, 0, 0, 0);
    let (mut accs, mut bwts) = (Vec::new(), Vec::new());
    let mut causes = [0; 3];
    for (name, r) in runs {
        let rows: Vec<String> = (0..r.tasks()).map(|j| r.row_letters(j)).collect();
        let (k, m) = r.lower_triangle();
        let c = r.cause_counts();
        let fmt = |v: Option<f64>, sign: bool| match v {
            Some(v) if sign => format!("{v:+.2}"),
            Some(v) => format!("{v:.2}"),
            None => "-".into(),
        };
        let _ = writeln!(
            s,
            "| {name} | `{}` | {} | {} | {k}/{m} | {} | {} | {} | {} |",
            rows.join(" "),
            fmt(r.acc(), false),
            fmt(r.bwt(), true),
            r.local_failures(),
            c[0],
            c[1],
            c[2]
        );
        ok += k;
        n += m;
        whole += usize::from(k == m);
        ends += usize::from(r.acc() == Some(1.0));
        accs.extend(r.acc());
        bwts.extend(r.bwt());
        for (t, v) in causes.iter_mut().zip(c) {
            *t += v;
        }
    }
    let mean = |v: &[f64]| {
        if v.is_empty() {
            "-".to_string()
        } else {
            format!("{:.3}", v.iter().sum::<f64>() / v.len() as f64)
        }
    };
    let _ = writeln!(
        s,
        "\n{} run(s): lower-triangle entries {ok}/{n} ({:.0} %); whole triangle on {whole}; every task after the last on {ends}; mean ACC {}, mean BWT {}; failing entries (a) {} (b) {} (c) {}.",
        runs.len(),
        100.0 * ok as f64 / n.max(1) as f64,
        mean(&accs),
        mean(&bwts),
        causes[0],
        causes[1],
        causes[2]
    );
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::results::Evaluation;

    fn row(task: usize, solved: bool, held: &[bool]) -> TaskResult {
        TaskResult {
            task,
            condition: task,
            iterations: 1,
            solved,
            local_cost: 0.0,
            local_goal_error: 0.0,
            local_benchmark: None,
            local_successes: 0,
            samples: 1,
            train_points: 0,
            steps: None,
            global: held
                .iter()
                .enumerate()
                .map(|(i, h)| Evaluation {
                    task: i,
                    condition: i,
                    cost: 0.0,
                    goal_error: 0.0,
                    success: true,
                    held: *h,
                    benchmark: None,
                    noisy: None,
                })
                .collect(),
        }
    }

    /// The peg's seed 3 row of issue 26 (`.`, `.Y`, `.YY`, `YYYY`), by hand: ACC 1, BWT
    /// (1 − 0) + (1 − 1) + (1 − 1) over 3 = 1/3, 7 of 10; every failure is task 1 never learned
    /// but for the last row: (b).
    #[test]
    fn scores_and_causes_by_hand() {
        let rows = [
            row(0, true, &[false]),
            row(1, true, &[false, true]),
            row(2, true, &[false, true, true]),
            row(3, true, &[true, true, true, true]),
        ];
        let r = Retention::of(&rows);
        assert_eq!(r.acc(), Some(1.0));
        assert!((r.bwt().unwrap() - 1.0 / 3.0).abs() < 1e-15);
        assert_eq!(r.lower_triangle(), (7, 10));
        assert_eq!(r.cause_counts(), [0, 3, 0]);
        assert_eq!(r.row_letters(2), ".YY");
        assert!(r.text().contains("after task  4: YYYY 4/4"), "{}", r.text());
    }

    /// Forgetting, a teacher's failure, and a task missing from a row.
    #[test]
    fn forgetting_teacher_and_missing_entries() {
        let mut third = row(2, false, &[false, true, false]);
        third.global.remove(1); // task 2 not evaluated: a failure
        let rows = [row(0, true, &[true]), row(1, true, &[true, true]), third];
        let r = Retention::of(&rows);
        assert_eq!(r.row_letters(2), "...");
        assert_eq!(r.cause(2, 0), Some(Cause::Forgetting));
        assert_eq!(r.cause(2, 1), Some(Cause::Forgetting));
        assert_eq!(r.cause(2, 2), Some(Cause::Teacher));
        assert_eq!(r.cause(1, 1), None);
        // (0 − 1) + (0 − 1) over 2.
        assert_eq!(r.bwt(), Some(-1.0));
        assert_eq!(r.acc(), Some(0.0));
        assert_eq!(r.local_failures(), 1);
        assert!(
            r.markdown().contains("| 3 | 3 | (a) teacher |"),
            "{}",
            r.markdown()
        );
        assert!(r.scores_line().contains("failed on 1 of 3 tasks"));
        // One task: no BWT.
        assert_eq!(Retention::of(&rows[..1]).bwt(), None);
        let t = table(&[
            ("s1".into(), r.clone()),
            ("s2".into(), Retention::of(&rows[..2])),
        ]);
        assert!(
            t.contains("| s1 | `Y YY ...` | 0.00 | -1.00 | 3/6 | 1 | 1 | 0 | 2 |"),
            "{t}"
        );
        assert!(t.contains("lower-triangle entries 6/9 (67 %); whole triangle on 1; every task after the last on 1"), "{t}");
    }
}
