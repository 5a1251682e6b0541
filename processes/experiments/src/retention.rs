//! The retention experiment (docs/design.md §7): per environment and method, the retention
//! matrix of each seed's run (after task j, which of tasks 1..j the policy alone holds), with
//! ACC, BWT, the lower triangle and the causes of its failures, and their totals. SMT-GPS and
//! Policy1 (λ = 0) on both environments; the runs are the ones Table II and Fig. 4 use
//! (`runs/pendulum-smtgps-s<seed>`, `runs/peg-<method>-s<seed>`), so `all` makes each once.
//! The batch bound (every task's data at once) is not among them: the pipeline has no such
//! mode (the in-process `policy_study` example's `JOINT=1` is the nearest).

use std::fmt::Write as _;
use std::time::Instant;

use anyhow::Context;

use crate::{Job, Method, over_seeds};
use smtgps_outputs::retention::{Retention, table};

/// Runs the retention experiment; returns why it is partial, if it is.
pub fn run(job: &Job) -> anyhow::Result<Option<String>> {
    let started = Instant::now();
    let dir = job.folder("retention")?;
    let s = &job.settings;
    let pend_text =
        std::fs::read_to_string(&s.pendulum).with_context(|| s.pendulum.display().to_string())?;
    let mut md = String::from(
        "# Retention: after each task, the tasks the policy alone holds\n\n\
         Per seed: after task j, tasks 1..j (Y: the policy alone, noiseless, passes the hold test: \
         the success test at x_T and at the `[ilqr] hold_steps` states before it). ACC is the mean \
         success after the last task, BWT the mean change of task i's success from right after task \
         i to the end (GEM); causes: (a) the local controller failed, (b) imitation, (c) forgetting. \
         The paper's claim (Table II, Fig. 4) is a full lower triangle for SMT-GPS.\n",
    );
    let mut csv = String::from("environment,method,seed,after_task,task,held\n");
    let mut partial = None;
    for method in [Method::Smtgps, Method::Policy1] {
        // SMT-GPS's pendulum runs are Table II's: the config as it is, under its name there.
        let pend = if method == Method::Smtgps {
            job.plain_config(&s.pendulum, "pendulum.toml")?
        } else {
            let mut doc: toml_edit::DocumentMut = pend_text
                .parse()
                .with_context(|| format!("{} is not TOML", s.pendulum.display()))?;
            doc["policy"]["mode"] = toml_edit::value(method.key());
            let name = format!("pendulum-{}.toml", method.key());
            let p = job.folder("configs")?.join(&name);
            std::fs::write(&p, doc.to_string()).with_context(|| p.display().to_string())?;
            (p, doc.to_string())
        };
        let (path, text, _) = job.peg_config(method)?;
        let peg = (path, text);
        for (env, config, seeds) in [("pendulum", &pend, s.seeds), ("peg", &peg, s.peg_seeds)] {
            let name = format!("{env}-{}", method.key());
            let p = over_seeds(seeds, |seed| {
                let run = job.ensure_run("run", &name, config, seed)?;
                Retention::load(&run).map_err(anyhow::Error::msg)
            });
            let _ = writeln!(md, "\n## {env}, {}\n", method.label());
            let named: Vec<(String, Retention)> = p
                .done
                .iter()
                .map(|(seed, r)| (format!("seed {seed}"), r.clone()))
                .collect();
            md.push_str(&table(&named));
            for (seed, r) in &p.done {
                for (j, row) in r.success.iter().enumerate() {
                    for (i, held) in row.iter().enumerate() {
                        let _ = writeln!(
                            csv,
                            "{env},{},{seed},{},{},{}",
                            method.key(),
                            j + 1,
                            i + 1,
                            u8::from(*held)
                        );
                    }
                }
            }
            if partial.is_none() {
                partial = p.partial;
            }
        }
    }
    md.push_str(&job.provenance(started, partial.as_deref()));
    for (name, text) in [("retention.md", &md), ("retention.csv", &csv)] {
        let p = dir.join(name);
        std::fs::write(&p, text).with_context(|| p.display().to_string())?;
    }
    Ok(partial)
}
