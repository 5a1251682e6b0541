//! Fig. 4: the peg's global policy, SMT-GPS against Policy1 (λ = 0), after each task, at
//! positions drawn around each training condition: the final distance to the target and the
//! success rate, per neighbourhood. It shows whether Policy1 forgets the early tasks.

use std::fmt::Write as _;
use std::time::Instant;

use anyhow::Context;

use crate::evaluate::{Outcome, evaluate, in_group, success_rate};
use crate::plot::{Mark, Panel, Series, draw};
use crate::positions::{Position, around, training_offsets};
use crate::stats::{fmt_mean_std, mean_std};
use crate::{Job, Method, over_seeds};

const METHODS: [Method; 2] = [Method::Smtgps, Method::Policy1];

/// (success rate, mean distance) of each seed.
type PerSeed = Vec<(f64, f64)>;

/// One seed of one method: the outcomes after each task (index = tasks trained − 1).
struct SeedResult {
    after: Vec<Vec<Outcome>>,
}

/// Per-neighbourhood share of successes and mean distance of `outcomes`.
fn by_group(positions: &[Position], outcomes: &[Outcome], groups: usize) -> Vec<(f64, f64)> {
    (0..groups)
        .map(|g| {
            let o = in_group(positions, outcomes, g);
            (
                success_rate(&o),
                o.iter().map(|o| o.distance).sum::<f64>() / o.len().max(1) as f64,
            )
        })
        .collect()
}

/// Runs Fig. 4; returns why it is partial, if it is.
pub fn run(job: &Job) -> anyhow::Result<Option<String>> {
    let started = Instant::now();
    let dir = job.folder("fig4")?;
    let s = &job.settings;
    let mut results: Vec<(Method, Vec<(u64, SeedResult)>)> = Vec::new();
    let mut partial = None;
    let mut setup = None;
    for method in METHODS {
        let (path, text, config) = job.peg_config(method)?;
        let order = config.run().task_order.clone();
        let positions = around(&training_offsets(&config), s.fig4_per_task, s.fig4_radius);
        let p = over_seeds(s.peg_seeds, |seed| {
            let run = job.peg_run(method, &(path.clone(), text.clone()), seed)?;
            let mut after = Vec::new();
            for n in 1..=order.len() {
                job.bar.set_message(format!(
                    "fig4: {} seed {seed} after task {n}",
                    method.label()
                ));
                // A task whose local controller failed trains nothing: the policy is the one before.
                let ckpt = smtgps_outputs::hold::last_checkpoint(&run, n)
                    .with_context(|| format!("{}: no checkpoint up to task {n}", run.display()))?;
                after.push(evaluate(&config, &ckpt, &positions, s.threads())?);
                job.bar.inc(1);
            }
            Ok(SeedResult { after })
        });
        results.push((method, p.done));
        setup = Some((order.len(), positions));
        if p.partial.is_some() {
            partial = p.partial;
            break;
        }
    }
    let Some((tasks, positions)) = setup else {
        return Ok(partial);
    };
    write(
        job,
        &dir,
        tasks,
        &positions,
        &results,
        started,
        partial.as_deref(),
    )?;
    Ok(partial)
}

/// The results of all seeds and methods, with the per-neighbourhood statistics.
struct Fig4<'a> {
    tasks: usize,
    positions: &'a [Position],
    results: &'a [(Method, Vec<(u64, SeedResult)>)],
    /// stats[method][after][group] = per-seed (success, distance).
    stats: Vec<Vec<Vec<PerSeed>>>,
}

impl Fig4<'_> {
    /// Per seed, the success rate (or the mean distance) of method `m` after task `a + 1` near
    /// task `g + 1`.
    fn col(&self, m: usize, a: usize, g: usize, dist: bool) -> Vec<f64> {
        self.stats
            .get(m)
            .map(|s| {
                s[a][g]
                    .iter()
                    .map(|v| if dist { v.1 } else { v.0 })
                    .collect()
            })
            .unwrap_or_default()
    }
}

fn write(
    job: &Job,
    dir: &std::path::Path,
    tasks: usize,
    positions: &[Position],
    results: &[(Method, Vec<(u64, SeedResult)>)],
    started: Instant,
    partial: Option<&str>,
) -> anyhow::Result<()> {
    std::fs::write(dir.join("fig4.csv"), csv(positions, results)).context("fig4.csv")?;
    // stats[method][after][group] = per-seed (success, distance).
    let stats = results
        .iter()
        .map(|(_, seeds)| {
            (0..tasks)
                .map(|a| {
                    let per_seed: Vec<Vec<(f64, f64)>> = seeds
                        .iter()
                        .filter(|(_, r)| r.after.len() > a)
                        .map(|(_, r)| by_group(positions, &r.after[a], tasks))
                        .collect();
                    (0..tasks)
                        .map(|g| per_seed.iter().map(|v| v[g]).collect())
                        .collect()
                })
                .collect()
        })
        .collect();
    let f = Fig4 {
        tasks,
        positions,
        results,
        stats,
    };
    let md = markdown(job, &f) + &job.provenance(started, partial);
    std::fs::write(dir.join("fig4.md"), md).context("fig4.md")?;
    draw_trends(dir, &f)?;
    draw_positions(dir, &f)
}

/// One row per (method, seed, task after which, position).
fn csv(positions: &[Position], results: &[(Method, Vec<(u64, SeedResult)>)]) -> String {
    let mut csv = String::from("method,seed,after_task,near_task,x,y,distance,cost,success\n");
    for (m, seeds) in results {
        for (seed, r) in seeds {
            for (a, outs) in r.after.iter().enumerate() {
                for (p, o) in positions.iter().zip(outs) {
                    let _ = writeln!(
                        csv,
                        "{},{seed},{},{},{:.6},{:.6},{:.6},{:.6},{}",
                        m.key(),
                        a + 1,
                        p.group + 1,
                        p.offset[0],
                        p.offset[1],
                        o.distance,
                        o.cost,
                        if o.success { "yes" } else { "no" }
                    );
                }
            }
        }
    }
    csv
}

/// The table per (task after which, neighbourhood) and the verdict on the early tasks.
fn markdown(job: &Job, f: &Fig4) -> String {
    let (tasks, positions, results) = (f.tasks, f.positions, f.results);
    let col = |m, a, g, dist| f.col(m, a, g, dist);
    let n_seeds: Vec<usize> = results.iter().map(|(_, s)| s.len()).collect();
    let s = &job.settings;
    let mut md = format!(
        "# Fig. 4: SMT-GPS vs Policy1 around the training conditions (peg)\n\n\
         The global policy alone, noiseless, after each task, at {} positions: {} drawn uniformly within ±{} m \
         (x and y) of each training condition's base offset (fixed draws, the same for both methods). \
         Success: distance < 0.06 m at T. Mean ± std over seeds (SMT-GPS: {} seeds, Policy1: {}).\n\n\
         The paper (Fig. 4, no numbers printed): after the four tasks SMT-GPS completes the insertion \
         almost everywhere, while Policy1 \"fails in some areas around the training tasks\".\n\n\
         | after task | near task | SMT-GPS success | Policy1 success | SMT-GPS distance (m) | Policy1 distance (m) |\n|---|---|---|---|---|---|\n",
        positions.len(),
        s.fig4_per_task,
        s.fig4_radius,
        n_seeds.first().copied().unwrap_or(0),
        n_seeds.get(1).copied().unwrap_or(0),
    );
    for a in 0..tasks {
        for g in 0..tasks {
            let _ = writeln!(
                md,
                "| {} | {} | {} | {} | {} | {} |",
                a + 1,
                g + 1,
                fmt_mean_std(&col(0, a, g, false), 2),
                fmt_mean_std(&col(1, a, g, false), 2),
                fmt_mean_std(&col(0, a, g, true), 4),
                fmt_mean_std(&col(1, a, g, true), 4)
            );
        }
    }
    // The verdict: after the last task, the early neighbourhoods' success, seed by seed.
    let last = tasks - 1;
    let early = |m: usize| -> Vec<f64> {
        let Some((_, seeds)) = results.get(m) else {
            return Vec::new();
        };
        seeds
            .iter()
            .filter(|(_, r)| r.after.len() == tasks)
            .map(|(_, r)| {
                let v = by_group(positions, &r.after[last], tasks);
                v[..last].iter().map(|x| x.0).sum::<f64>() / last.max(1) as f64
            })
            .collect()
    };
    let (e_s, e_p) = (early(0), early(1));
    let _ = write!(
        md,
        "\n## After the last task, near the early tasks (1–{last})\n\n| seed | SMT-GPS success | Policy1 success |\n|---|---|---|\n"
    );
    for (i, v) in e_s.iter().enumerate() {
        let _ = writeln!(
            md,
            "| {} | {:.3} | {} |",
            i + 1,
            v,
            e_p.get(i).map_or("–".into(), |p| format!("{p:.3}"))
        );
    }
    if !e_s.is_empty() && e_s.len() == e_p.len() {
        let below = e_s.iter().zip(&e_p).filter(|(a, b)| b < a).count();
        let (ms, mp) = (mean_std(&e_s).0, mean_std(&e_p).0);
        let _ = writeln!(
            md,
            "\nPolicy1 is below SMT-GPS on {below} of {} seeds; mean {mp:.3} against {ms:.3} ({:+.3}). {}",
            e_s.len(),
            mp - ms,
            if below == e_s.len() && mp < ms {
                "Policy1 forgets the early tasks measurably more than SMT-GPS."
            } else {
                "So Policy1 is not measurably below SMT-GPS on every seed: the figure does not show EWC protecting the early tasks reliably."
            }
        );
    }
    md
}

/// Per neighbourhood, the success and the distance over the tasks.
fn draw_trends(dir: &std::path::Path, f: &Fig4) -> anyhow::Result<()> {
    let (tasks, results) = (f.tasks, f.results);
    let col = |m, a, g, dist| f.col(m, a, g, dist);
    for (file, dist, label, range) in [
        ("fig4-success.svg", false, "success rate", Some((0.0, 1.05))),
        ("fig4-distance.svg", true, "final distance (m)", None),
    ] {
        let panels: Vec<Panel> = (0..tasks)
            .map(|g| Panel {
                title: format!("near task {}", g + 1),
                x_desc: "after task".into(),
                y_desc: label.into(),
                y_range: range,
                series: results
                    .iter()
                    .enumerate()
                    .map(|(m, (method, _))| Series {
                        label: method.label().into(),
                        color: m,
                        mark: Mark::Line,
                        points: (0..tasks)
                            .filter_map(|a| {
                                let v = col(m, a, g, dist);
                                (!v.is_empty()).then(|| {
                                    let (mu, sd) = mean_std(&v);
                                    ((a + 1) as f64, mu, sd)
                                })
                            })
                            .collect(),
                    })
                    .collect(),
            })
            .collect();
        draw(
            &dir.join(file),
            &format!("Fig. 4: peg, SMT-GPS vs Policy1, {label} (mean ± std over seeds)"),
            tasks.div_ceil(2),
            2,
            &panels,
        )?;
    }
    Ok(())
}

/// Where the first seed's policy succeeds after the last task.
fn draw_positions(dir: &std::path::Path, f: &Fig4) -> anyhow::Result<()> {
    let (tasks, positions, results) = (f.tasks, f.positions, f.results);
    let last = tasks - 1;
    let panels: Vec<Panel> = results
        .iter()
        .filter_map(|(m, seeds)| {
            let (seed, r) = seeds.first()?;
            let outs = r.after.get(last)?;
            let pick = |ok: bool| -> Vec<(f64, f64, f64)> {
                positions
                    .iter()
                    .zip(outs)
                    .filter(|(_, o)| o.success == ok)
                    .map(|(p, _)| (p.offset[0], p.offset[1], 0.0))
                    .collect()
            };
            Some(Panel {
                title: format!("{}, seed {seed}, after task {tasks}", m.label()),
                x_desc: "base offset x (m)".into(),
                y_desc: "base offset y (m)".into(),
                y_range: None,
                series: vec![
                    Series {
                        label: "success".into(),
                        color: 2,
                        mark: Mark::Points,
                        points: pick(true),
                    },
                    Series {
                        label: "failure".into(),
                        color: 1,
                        mark: Mark::Points,
                        points: pick(false),
                    },
                ],
            })
        })
        .collect();
    if !panels.is_empty() {
        draw(
            &dir.join("fig4-positions.svg"),
            "Fig. 4: where the policy alone inserts the peg",
            1,
            panels.len(),
            &panels,
        )?;
    }
    Ok(())
}
