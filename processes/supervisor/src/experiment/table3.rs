//! Table III: the peg's global policy after the last task at the 120 held-out positions
//! (30 in each quadrant of the square the training conditions span): mean final distance, mean
//! cost and success rate, beside the paper's SMT-GPS and MDGPS rows.

use std::fmt::Write as _;
use std::time::Instant;

use anyhow::Context;

use super::evaluate::{Outcome, evaluate};
use super::positions::held_out;
use super::stats::fmt_mean_std;
use super::{Job, Method, over_seeds};

/// The quadrants in the order `held_out` draws them.
const QUADRANTS: [&str; 4] = [
    "x low, y low",
    "x low, y high",
    "x high, y high",
    "x high, y low",
];

/// Runs Table III; returns why it is partial, if it is.
pub fn run(job: &Job) -> anyhow::Result<Option<String>> {
    let started = Instant::now();
    let dir = job.folder("table3")?;
    let s = &job.settings;
    let (path, text, config) = job.peg_config(Method::Smtgps)?;
    let order = config.run().task_order.clone();
    let conditions = config.conditions();
    let train: Vec<[f64; 2]> = order
        .iter()
        .map(|&c| [conditions[c][0], conditions[c][1]])
        .collect();
    let positions = held_out(&train, s.table3_per_quadrant);
    let tasks = order.len();
    let p = over_seeds(s.peg_seeds, |seed| -> anyhow::Result<Vec<Outcome>> {
        let run = job.ensure_run("run", "peg-smtgps", &(path.clone(), text.clone()), seed)?;
        job.bar.set_message(format!("table3: seed {seed}"));
        let ckpt = crate::hold::last_checkpoint(&run, tasks)
            .with_context(|| format!("{}: no checkpoint", run.display()))?;
        let out = evaluate(&config, &ckpt, &positions, s.threads)?;
        job.bar.inc(1);
        Ok(out)
    });
    let mut csv = String::from("method,seed,position,quadrant,x,y,distance,cost,success\n");
    for (seed, outs) in &p.done {
        for (i, (q, o)) in positions.iter().zip(outs).enumerate() {
            let _ = writeln!(
                csv,
                "smtgps,{seed},{i},{},{:.6},{:.6},{:.6},{:.6},{}",
                q.group + 1,
                q.offset[0],
                q.offset[1],
                o.distance,
                o.cost,
                if o.success { "yes" } else { "no" }
            );
        }
    }
    std::fs::write(dir.join("table3.csv"), csv).context("table3.csv")?;
    let per_seed =
        |f: &dyn Fn(&[Outcome]) -> f64| -> Vec<f64> { p.done.iter().map(|(_, o)| f(o)).collect() };
    let n = positions.len().max(1) as f64;
    let dist = per_seed(&|o| o.iter().map(|o| o.distance).sum::<f64>() / n);
    let cost = per_seed(&|o| o.iter().map(|o| o.cost).sum::<f64>() / n);
    let succ = per_seed(&|o| o.iter().filter(|o| o.success).count() as f64 / n);
    let mut md = format!(
        "# Table III: peg, SMT-GPS vs MDGPS on {} held-out positions\n\n\
         The global policy alone after the last task, noiseless, at {} base offsets drawn uniformly in each quadrant of the square the \
         training conditions span (fixed draws). Distance: ‖points − targets‖ at T (m). Cost: eq. 19 summed over the 100 steps \
         (ours is a cost, positive; the paper prints a reward, negative, in its own scale). Mean ± std over {} seeds.\n\n\
         | algorithm | distance to target | average cost | success rate |\n|---|---|---|---|\n\
         | SMT-GPS (paper) | 0.009096 | −584.2872 | 0.9667 |\n\
         | MDGPS (paper) | 0.007466 | −587.5530 | 0.9833 |\n\
         | **SMT-GPS (ours)** | {} | {} | {} |\n\
         | MDGPS (ours) | not built yet (issue 12) | | |\n",
        positions.len(),
        s.table3_per_quadrant,
        p.done.len(),
        fmt_mean_std(&dist, 4),
        fmt_mean_std(&cost, 1),
        fmt_mean_std(&succ, 3),
    );
    let _ = write!(
        md,
        "\n| seed | distance | cost | success rate |\n|---|---|---|---|\n"
    );
    for (i, (seed, _)) in p.done.iter().enumerate() {
        let _ = writeln!(
            md,
            "| {seed} | {:.4} | {:.1} | {:.3} |",
            dist[i], cost[i], succ[i]
        );
    }
    let _ = write!(md, "\n| quadrant | success rate |\n|---|---|\n");
    for (g, quadrant) in QUADRANTS.iter().enumerate() {
        let v: Vec<f64> = p
            .done
            .iter()
            .map(|(_, o)| {
                let hits: Vec<&Outcome> = positions
                    .iter()
                    .zip(o)
                    .filter(|(q, _)| q.group == g)
                    .map(|(_, o)| o)
                    .collect();
                hits.iter().filter(|o| o.success).count() as f64 / hits.len().max(1) as f64
            })
            .collect();
        let _ = writeln!(md, "| {} ({}) | {} |", g + 1, quadrant, fmt_mean_std(&v, 3));
    }
    let ok = !succ.is_empty() && succ.iter().all(|s| *s >= 0.95);
    let _ = writeln!(
        md,
        "\nTarget success ≥ 0.95: {}.",
        if ok { "met on every seed" } else { "not met" }
    );
    md.push_str(&job.provenance(started, p.partial.as_deref()));
    std::fs::write(dir.join("table3.md"), md).context("table3.md")?;
    Ok(p.partial)
}
