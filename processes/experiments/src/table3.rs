//! Table III: the peg's global policy at the 120 held-out positions (30 in each quadrant of the
//! square the training conditions span): mean final distance, mean cost and success rate, of
//! SMT-GPS after its last task and of MDGPS (every condition trained at once: `smtgps run` with
//! `[policy] mode = "mdgps"`, through the same worker processes) after its last iteration,
//! beside the paper's two rows.

use std::fmt::Write as _;
use std::time::Instant;

use anyhow::Context;

use crate::evaluate::{Outcome, evaluate, in_group, success_rate};
use crate::positions::{Position, held_out, training_offsets};
use crate::stats::{fmt_mean_std, mean_std};
use crate::{Job, Method, Progress, over_seeds};

/// The quadrants in the order `held_out` draws them.
const QUADRANTS: [&str; 4] = [
    "x low, y low",
    "x low, y high",
    "x high, y high",
    "x high, y low",
];

/// One algorithm's seeds: its name, and the outcomes at the positions per seed.
struct Algorithm {
    key: &'static str,
    label: &'static str,
    seeds: Progress<Vec<Outcome>>,
}

impl Algorithm {
    /// Per seed, `f` of its outcomes.
    fn per_seed(&self, f: impl Fn(&[Outcome]) -> f64) -> Vec<f64> {
        self.seeds.done.iter().map(|(_, o)| f(o)).collect()
    }
    fn distance(&self) -> Vec<f64> {
        self.per_seed(|o| o.iter().map(|o| o.distance).sum::<f64>() / o.len().max(1) as f64)
    }
    fn cost(&self) -> Vec<f64> {
        self.per_seed(|o| o.iter().map(|o| o.cost).sum::<f64>() / o.len().max(1) as f64)
    }
    fn success(&self) -> Vec<f64> {
        self.per_seed(|o| o.iter().filter(|o| o.success).count() as f64 / o.len().max(1) as f64)
    }
}

/// Runs Table III; returns why it is partial, if it is.
pub fn run(job: &Job) -> anyhow::Result<Option<String>> {
    let started = Instant::now();
    let dir = job.folder("table3")?;
    let s = &job.settings;
    let (path, text, config) = job.peg_config(Method::Smtgps)?;
    let (mdgps_path, mdgps_text, _) = job.peg_config(Method::Mdgps)?;
    let order = config.run().task_order.clone();
    let positions = held_out(&training_offsets(&config), s.table3_per_quadrant);
    let tasks = order.len();
    let measure = |method: Method, cfg: &(std::path::PathBuf, String)| {
        over_seeds(s.peg_seeds, |seed| -> anyhow::Result<Vec<Outcome>> {
            let run = job.peg_run(method, cfg, seed)?;
            job.bar
                .set_message(format!("table3: peg-{} seed {seed}", method.key()));
            let ckpt = smtgps_outputs::hold::last_checkpoint(&run, tasks)
                .with_context(|| format!("{}: no checkpoint", run.display()))?;
            let out = evaluate(&config, &ckpt, &positions, s.threads())?;
            job.bar.inc(1);
            Ok(out)
        })
    };
    let smtgps = Algorithm {
        key: "smtgps",
        label: "SMT-GPS",
        seeds: measure(Method::Smtgps, &(path, text)),
    };
    let mdgps = Algorithm {
        key: "mdgps",
        label: "MDGPS",
        seeds: if smtgps.seeds.partial.is_none() {
            measure(Method::Mdgps, &(mdgps_path, mdgps_text))
        } else {
            Progress {
                done: Vec::new(),
                partial: Some("not started".into()),
            }
        },
    };
    let partial = smtgps.seeds.partial.clone().or(mdgps.seeds.partial.clone());
    let algorithms = [smtgps, mdgps];
    std::fs::write(dir.join("table3.csv"), csv(&positions, &algorithms)).context("table3.csv")?;
    let md = markdown(job, &positions, &algorithms) + &job.provenance(started, partial.as_deref());
    std::fs::write(dir.join("table3.md"), md).context("table3.md")?;
    Ok(partial)
}

/// One row per (algorithm, seed, position).
fn csv(positions: &[Position], algorithms: &[Algorithm]) -> String {
    let mut csv = String::from("method,seed,position,quadrant,x,y,distance,cost,success\n");
    for a in algorithms {
        for (seed, outs) in &a.seeds.done {
            for (i, (q, o)) in positions.iter().zip(outs).enumerate() {
                let _ = writeln!(
                    csv,
                    "{},{seed},{i},{},{:.6},{:.6},{:.6},{:.6},{}",
                    a.key,
                    q.group + 1,
                    q.offset[0],
                    q.offset[1],
                    o.distance,
                    o.cost,
                    if o.success { "yes" } else { "no" }
                );
            }
        }
    }
    csv
}

/// The table beside the paper's, per seed and per quadrant, and the targets' check.
fn markdown(job: &Job, positions: &[Position], algorithms: &[Algorithm]) -> String {
    let s = &job.settings;
    let mut md = format!(
        "# Table III: peg, SMT-GPS vs MDGPS on {} held-out positions\n\n\
         The global policy alone, noiseless, at {} base offsets drawn uniformly in each quadrant of the square the \
         training conditions span (fixed draws): SMT-GPS after its last task, MDGPS (`smtgps mdgps`: every condition \
         from the start, its default iterations and S-step length) after its last iteration. Distance: ‖points − targets‖ at T (m). \
         Cost: eq. 19 summed over the 100 steps (ours is a cost, positive; the paper prints a reward, negative, in its \
         own scale). Mean ± std over seeds (SMT-GPS {}, MDGPS {}).\n\n\
         | algorithm | distance to target | average cost | success rate |\n|---|---|---|---|\n\
         | SMT-GPS (paper) | 0.009096 | −584.2872 | 0.9667 |\n\
         | MDGPS (paper) | 0.007466 | −587.5530 | 0.9833 |\n",
        positions.len(),
        s.table3_per_quadrant,
        algorithms[0].seeds.done.len(),
        algorithms[1].seeds.done.len(),
    );
    for a in algorithms {
        let _ = writeln!(
            md,
            "| **{} (ours)** | {} | {} | {} |",
            a.label,
            fmt_mean_std(&a.distance(), 4),
            fmt_mean_std(&a.cost(), 1),
            fmt_mean_std(&a.success(), 3)
        );
    }
    let _ = write!(
        md,
        "\n| algorithm | seed | distance | cost | success rate |\n|---|---|---|---|---|\n"
    );
    for a in algorithms {
        let (d, c, r) = (a.distance(), a.cost(), a.success());
        for (i, (seed, _)) in a.seeds.done.iter().enumerate() {
            let _ = writeln!(
                md,
                "| {} | {seed} | {:.4} | {:.1} | {:.3} |",
                a.label, d[i], c[i], r[i]
            );
        }
    }
    let _ = write!(
        md,
        "\n| quadrant | SMT-GPS success | MDGPS success |\n|---|---|---|\n"
    );
    for (g, quadrant) in QUADRANTS.iter().enumerate() {
        let rate = |a: &Algorithm| {
            fmt_mean_std(&a.per_seed(|o| success_rate(&in_group(positions, o, g))), 3)
        };
        let _ = writeln!(
            md,
            "| {} ({quadrant}) | {} | {} |",
            g + 1,
            rate(&algorithms[0]),
            rate(&algorithms[1])
        );
    }
    let (smt, md_rate) = (algorithms[0].success(), algorithms[1].success());
    let every = !smt.is_empty() && smt.iter().all(|s| *s >= 0.95);
    let _ = writeln!(
        md,
        "\nTargets: SMT-GPS success ≥ 0.95 on every seed: {}. Within 0.02 of MDGPS (mean {} against {}): {}.",
        if every { "met" } else { "not met" },
        fmt_mean_std(&smt, 3),
        fmt_mean_std(&md_rate, 3),
        if !smt.is_empty() && !md_rate.is_empty() && mean_std(&smt).0 >= mean_std(&md_rate).0 - 0.02
        {
            "met"
        } else {
            "not met"
        }
    );
    md
}
