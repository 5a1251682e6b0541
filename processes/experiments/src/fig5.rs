//! Fig. 5: per-weight Fisher differences F_i − F_T (T the last task) in the second hidden
//! layer's weights (the paper's "layer 3"), SMT-GPS against Policy1, from the anchors the last
//! checkpoint holds (each F_i is task i's diagonal Fisher at its θ_i on its own data; Policy1's
//! are computed and stored too, with λ = 0).

use std::fmt::Write as _;
use std::time::Instant;

use anyhow::{Context, bail};
use smtgps_shared::policy::PolicyLearner;

use crate::plot::{Mark, Panel, Series, draw};
use crate::{Job, Method, over_seeds};

const METHODS: [Method; 2] = [Method::Smtgps, Method::Policy1];
/// The figure draws each bin of this many consecutive weights as its largest-magnitude value.
const BINS: usize = 1024;

/// F_i − F_T per earlier task i, over the layer's weights.
type Differences = Vec<Vec<f64>>;

/// Summary of one difference vector.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Diff {
    pub mean_abs: f64,
    pub max_abs: f64,
    pub rms: f64,
}

pub(crate) fn summarise(d: &[f64]) -> Diff {
    let n = d.len().max(1) as f64;
    Diff {
        mean_abs: d.iter().map(|x| x.abs()).sum::<f64>() / n,
        max_abs: d.iter().fold(0.0, |m: f64, x| m.max(x.abs())),
        rms: (d.iter().map(|x| x * x).sum::<f64>() / n).sqrt(),
    }
}

/// The second hidden layer's F_i − F_T for i < T, from the learner's anchors.
fn differences(learner: &PolicyLearner) -> anyhow::Result<Differences> {
    let layout = learner.layout();
    if layout.n_layers() < 3 {
        bail!(
            "the policy has {} hidden layers; Fig. 5 needs two",
            layout.n_layers() - 1
        );
    }
    let w = layout.weight_range(1);
    let anchors = learner.anchors();
    let Some(last) = anchors.last() else {
        bail!("the checkpoint holds no anchors");
    };
    Ok(anchors[..anchors.len() - 1]
        .iter()
        .map(|a| w.clone().map(|j| a.fisher[j] - last.fisher[j]).collect())
        .collect())
}

/// Runs Fig. 5; returns why it is partial, if it is.
pub fn run(job: &Job) -> anyhow::Result<Option<String>> {
    let started = Instant::now();
    let dir = job.folder("fig5")?;
    let mut results: Vec<(Method, Vec<(u64, Differences)>)> = Vec::new();
    let mut partial = None;
    let mut tasks = 0;
    for method in METHODS {
        let (path, text, config) = job.peg_config(method)?;
        tasks = config.run().task_order.len();
        let p = over_seeds(job.settings.peg_seeds, |seed| {
            let run = job.peg_run(method, &(path.clone(), text.clone()), seed)?;
            let ckpt = smtgps_outputs::hold::last_checkpoint(&run, tasks)
                .with_context(|| format!("{}: no checkpoint", run.display()))?;
            let learner =
                PolicyLearner::load(&ckpt, None).with_context(|| ckpt.display().to_string())?;
            differences(&learner)
        });
        results.push((method, p.done));
        if p.partial.is_some() {
            partial = p.partial;
            break;
        }
    }
    std::fs::write(dir.join("fig5.csv"), csv(&results, tasks)).context("fig5.csv")?;
    let md = markdown(&results, tasks) + &job.provenance(started, partial.as_deref());
    std::fs::write(dir.join("fig5.md"), md).context("fig5.md")?;
    draw_first_seed(&dir, &results, tasks)?;
    Ok(partial)
}

/// Each method's seeds and their differences.
type Results = [(Method, Vec<(u64, Differences)>)];

/// One row per (method, seed, earlier task): the summary of its differences.
fn csv(results: &Results, tasks: usize) -> String {
    let mut csv = String::from("method,seed,task,last_task,mean_abs,max_abs,rms\n");
    for (m, seeds) in results {
        for (seed, diffs) in seeds {
            for (i, d) in diffs.iter().enumerate() {
                let s = summarise(d);
                let _ = writeln!(
                    csv,
                    "{},{seed},{},{tasks},{:.6e},{:.6e},{:.6e}",
                    m.key(),
                    i + 1,
                    s.mean_abs,
                    s.max_abs,
                    s.rms
                );
            }
        }
    }
    csv
}

/// The table of mean and largest |F_i − F_T| and the target's check.
fn markdown(results: &Results, tasks: usize) -> String {
    let stat = |m: usize, i: usize, f: fn(&Diff) -> f64| -> Vec<f64> {
        results
            .get(m)
            .map(|(_, seeds)| {
                seeds
                    .iter()
                    .filter_map(|(_, d)| d.get(i).map(|d| f(&summarise(d))))
                    .collect()
            })
            .unwrap_or_default()
    };
    let fmt = |v: &[f64]| -> String {
        if v.is_empty() {
            return "–".into();
        }
        let (m, s) = crate::stats::mean_std(v);
        format!("{m:.3e} ± {s:.1e}")
    };
    let mut md = format!(
        "# Fig. 5: Fisher differences F_i − F_{tasks} in the second hidden layer (peg)\n\n\
         Per weight of the second hidden layer, task i's diagonal Fisher minus the last task's, each at its own θ_i on its own D_i \
         (the anchors of the last checkpoint). Mean ± std over seeds (SMT-GPS {} seeds, Policy1 {}).\n\n\
         The paper (Fig. 5, no numbers printed): the differences are small and alike for SMT-GPS, larger for Policy1.\n\n\
         | task i | SMT-GPS mean \\|F_i − F_{tasks}\\| | Policy1 mean \\|F_i − F_{tasks}\\| | SMT-GPS max | Policy1 max |\n|---|---|---|---|---|\n",
        results.first().map_or(0, |r| r.1.len()),
        results.get(1).map_or(0, |r| r.1.len()),
    );
    let mut smaller = 0;
    let mut compared = 0;
    for i in 0..tasks.saturating_sub(1) {
        let (a, b) = (stat(0, i, |d| d.mean_abs), stat(1, i, |d| d.mean_abs));
        if !a.is_empty() && !b.is_empty() {
            compared += a.len().min(b.len());
            smaller += a.iter().zip(&b).filter(|(x, y)| x < y).count();
        }
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} |",
            i + 1,
            fmt(&a),
            fmt(&b),
            fmt(&stat(0, i, |d| d.max_abs)),
            fmt(&stat(1, i, |d| d.max_abs))
        );
    }
    let _ = writeln!(
        md,
        "\nSMT-GPS's mean |F_i − F_{tasks}| is the smaller in {smaller} of {compared} (seed, task) pairs. {}",
        if compared > 0 && smaller == compared {
            "The target (smaller for SMT-GPS than for Policy1) is met."
        } else {
            "The target (smaller for SMT-GPS than for Policy1 everywhere) is not met."
        }
    );
    md
}

/// The first seed's differences, weight by weight (binned to their extremes).
fn draw_first_seed(dir: &std::path::Path, results: &Results, tasks: usize) -> anyhow::Result<()> {
    let mut panels = Vec::new();
    for i in 0..tasks.saturating_sub(1) {
        for (m, (method, seeds)) in results.iter().enumerate() {
            let Some((seed, diffs)) = seeds.first() else {
                continue;
            };
            let d = &diffs[i];
            let bin = d.len().div_ceil(BINS).max(1);
            let points = d
                .chunks(bin)
                .enumerate()
                .map(|(b, c)| {
                    let v = c
                        .iter()
                        .copied()
                        .fold(0.0, |m: f64, x| if x.abs() > m.abs() { x } else { m });
                    ((b * bin) as f64, v, 0.0)
                })
                .collect();
            panels.push(Panel {
                title: format!("{}, seed {seed}: t{} − t{tasks}", method.label(), i + 1),
                x_desc: "weight index".into(),
                y_desc: "F_i − F_last".into(),
                y_range: None,
                series: vec![Series {
                    label: String::new(),
                    color: m,
                    mark: Mark::Points,
                    points,
                }],
            });
        }
    }
    if !panels.is_empty() {
        let cols = results.len().max(1);
        draw(
            &dir.join("fig5.svg"),
            &format!(
                "Fig. 5: Fisher differences per weight (each point: the extreme of {BINS}-ths of the layer)"
            ),
            panels.len().div_ceil(cols),
            cols,
            &panels,
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn summary_of_a_known_difference() {
        let s = summarise(&[3.0, -4.0, 0.0, 1.0]);
        assert_eq!(s.mean_abs, 2.0);
        assert_eq!(s.max_abs, 4.0);
        assert!((s.rms - (26.0f64 / 4.0).sqrt()).abs() < 1e-12);
    }
}
