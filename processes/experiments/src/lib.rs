//! `smtgps experiment table2|table3|fig4|fig5|retention|all --out DIR`: the paper's results regenerated
//! (docs/design.md §7). Each experiment makes the runs it needs with this executable's own
//! commands (`smtgps run` through the worker processes, `smtgps ddpg`, `smtgps mdgps`), evaluates their
//! checkpoints in-process, and writes into `DIR/<experiment>/`: a CSV, a markdown table with the
//! paper's numbers beside ours, SVG figures, the command and its wall time. The runs live in
//! `DIR/runs/` and are shared: `all` makes each once, and a second call reuses complete runs.
//! Ctrl-C stops the current run and leaves every experiment's outputs written for the seeds
//! done so far, marked partial.

mod csv;
mod evaluate;
mod fig4;
mod fig5;
mod plot;
mod positions;
mod retention;
mod runs;
mod stats;
mod table2;
mod table3;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use smtgps_process::worker::is_shutdown;
use smtgps_shared::config::Config;

pub use runs::RunOutcome;

/// Which result.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Which {
    /// Table II: pendulum, DDPG vs SMT-GPS after each task.
    Table2,
    /// Table III: peg, SMT-GPS vs MDGPS on the 120 held-out positions.
    Table3,
    /// Fig. 4: peg, SMT-GPS vs Policy1 at positions around the training conditions.
    Fig4,
    /// Fig. 5: peg, Fisher differences F_i − F_4 in the second hidden layer.
    Fig5,
    /// The retention matrix per seed (after task j, tasks 1..j), SMT-GPS and Policy1 on both
    /// environments, with ACC, BWT and the causes of the failures.
    Retention,
    /// All four.
    All,
}

/// The experiment's settings: the flags of `smtgps experiment`.
#[derive(Debug, Clone, clap::Args)]
pub struct Settings {
    /// Which result.
    #[arg(value_enum)]
    pub which: Which,
    /// The output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// The SMT-GPS pendulum config (Table II).
    #[arg(long, default_value = "configs/pendulum.toml")]
    pub pendulum: PathBuf,
    /// The peg config (Table III, Figs 4-5); its [policy] mode is set per method.
    #[arg(long, default_value = "configs/peg.toml")]
    pub peg: PathBuf,
    /// The DDPG config (Table II).
    #[arg(long, default_value = "configs/pendulum-ddpg.toml")]
    pub ddpg: PathBuf,
    /// Pendulum seeds 1..=N for SMT-GPS.
    #[arg(long, default_value_t = 5)]
    pub seeds: u64,
    /// DDPG seeds 1..=N (default: --seeds).
    #[arg(long)]
    pub ddpg_seeds: Option<u64>,
    /// Peg seeds 1..=N.
    #[arg(long, default_value_t = 3)]
    pub peg_seeds: u64,
    /// Fig. 4: positions drawn around each training condition.
    #[arg(long, default_value_t = 50)]
    pub fig4_per_task: usize,
    /// Fig. 4: half-width (m, in x and y) of the square they are drawn in.
    #[arg(long, default_value_t = 0.03)]
    pub fig4_radius: f64,
    /// Table III: positions per quadrant of the training conditions' square.
    #[arg(long, default_value_t = 30)]
    pub table3_per_quadrant: usize,
    /// Threads of the in-process policy evaluations (and of the one-thread runs made side by
    /// side).
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u64).range(1..))]
    pub threads: u64,
    /// The command line, for the record (filled in by the command).
    #[arg(skip)]
    pub command: String,
}

impl Settings {
    /// DDPG's seed count (default: the pendulum's).
    pub fn ddpg_seeds(&self) -> u64 {
        self.ddpg_seeds.unwrap_or(self.seeds)
    }

    fn threads(&self) -> usize {
        self.threads as usize
    }
}

/// What the experiments share: the settings, the progress bar, and where runs go.
pub(crate) struct Job {
    pub settings: Settings,
    pub bar: ProgressBar,
}

/// A method's name in file and run names, and in tables.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Method {
    Smtgps,
    Policy1,
    Mdgps,
}

impl Method {
    pub fn key(self) -> &'static str {
        match self {
            Method::Smtgps => "smtgps",
            Method::Policy1 => "policy1",
            Method::Mdgps => "mdgps",
        }
    }
    pub fn label(self) -> &'static str {
        match self {
            Method::Smtgps => "SMT-GPS",
            Method::Policy1 => "Policy1",
            Method::Mdgps => "MDGPS",
        }
    }
}

impl Job {
    /// `DIR/<name>/`, created.
    pub fn folder(&self, name: &str) -> anyhow::Result<PathBuf> {
        let d = self.settings.out.join(name);
        std::fs::create_dir_all(&d).with_context(|| d.display().to_string())?;
        Ok(d)
    }

    /// The peg config of `method`: the `--peg` file with `[policy] mode` set, written to
    /// `DIR/configs/peg-<method>.toml`; returns its path, its text and the parsed config.
    pub fn peg_config(&self, method: Method) -> anyhow::Result<(PathBuf, String, Config)> {
        let text = std::fs::read_to_string(&self.settings.peg)
            .with_context(|| self.settings.peg.display().to_string())?;
        let mut doc: toml_edit::DocumentMut = text
            .parse()
            .with_context(|| format!("{} is not TOML", self.settings.peg.display()))?;
        doc["policy"]["mode"] = toml_edit::value(method.key());
        self.write_config(&format!("peg-{}.toml", method.key()), &doc.to_string())
    }

    /// `path` as it is, written to `DIR/configs/<name>`.
    pub fn plain_config(&self, path: &Path, name: &str) -> anyhow::Result<(PathBuf, String)> {
        let text = std::fs::read_to_string(path).with_context(|| path.display().to_string())?;
        let dir = self.folder("configs")?;
        let p = dir.join(name);
        std::fs::write(&p, &text).with_context(|| p.display().to_string())?;
        Ok((p, text))
    }

    fn write_config(&self, name: &str, text: &str) -> anyhow::Result<(PathBuf, String, Config)> {
        let dir = self.folder("configs")?;
        let p = dir.join(name);
        std::fs::write(&p, text).with_context(|| p.display().to_string())?;
        let config = Config::parse(text, &p)?;
        Ok((p, text.to_string(), config))
    }

    /// Makes (or reuses) the peg run `DIR/runs/peg-<method>-s<seed>` of `smtgps run`.
    pub fn peg_run(
        &self,
        method: Method,
        config: &(PathBuf, String),
        seed: u64,
    ) -> anyhow::Result<PathBuf> {
        self.ensure_run("run", &format!("peg-{}", method.key()), config, seed)
    }

    /// The run `DIR/runs/<name>-s<seed>` of `command` on `config`.
    fn spec(
        &self,
        command: &'static str,
        name: &str,
        config: &(PathBuf, String),
        seed: u64,
    ) -> runs::RunSpec {
        runs::RunSpec {
            command,
            config: config.0.clone(),
            config_text: config.1.clone(),
            seed,
            dir: self
                .settings
                .out
                .join("runs")
                .join(format!("{name}-s{seed}")),
        }
    }

    /// Makes (or reuses) the run `DIR/runs/<name>-s<seed>` of `command` on `config`.
    pub fn ensure_run(
        &self,
        command: &'static str,
        name: &str,
        config: &(PathBuf, String),
        seed: u64,
    ) -> anyhow::Result<PathBuf> {
        let spec = self.spec(command, name, config, seed);
        let dir = spec.dir.clone();
        self.bar
            .set_message(format!("{command} {name} seed {seed}"));
        let outcome = runs::ensure(&spec)?;
        self.say(format!(
            "{} {name} seed {seed}: {}",
            match outcome {
                RunOutcome::Made => "made",
                RunOutcome::Reused => "reused",
            },
            dir.display()
        ));
        self.bar.inc(1);
        Ok(dir)
    }

    /// Makes the runs of `seeds` `self.settings.threads` at a time (each a one-thread job, as
    /// DDPG is), so that [`Job::ensure_run`] then finds them complete. Failures are left for
    /// that call to meet again and report.
    pub fn prefetch(
        &self,
        command: &'static str,
        name: &str,
        config: &(PathBuf, String),
        seeds: u64,
    ) {
        let next = std::sync::atomic::AtomicU64::new(1);
        std::thread::scope(|s| {
            for _ in 0..self.settings.threads().min(seeds as usize) {
                s.spawn(|| {
                    loop {
                        let seed = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                        if seed > seeds || is_shutdown() {
                            break;
                        }
                        if runs::is_complete(&self.spec(command, name, config, seed)) {
                            continue;
                        }
                        if let Err(e) = self.ensure_run(command, name, config, seed) {
                            self.say(format!("{name} seed {seed}: {e:#}"));
                        }
                    }
                });
            }
        });
    }

    /// A line for the user: above the bar on a terminal, on stderr otherwise.
    pub fn say(&self, line: String) {
        if self.bar.is_hidden() {
            eprintln!("{line}");
        } else {
            self.bar.println(line);
        }
    }

    /// The record each folder gets: the command, the configs, the wall time, and whether Ctrl-C
    /// cut it short.
    pub fn provenance(&self, started: Instant, partial: Option<&str>) -> String {
        let mut s = format!(
            "\n## Provenance\n\n- Command: `{}`\n- Build: commit `{}`\n- Configs: `{}` (copied into `configs/`)\n- Wall time of this call: {:.0} s on {} threads (runs it found complete in `runs/` were made by an earlier call and are not counted; each run's log beside its directory has its own times)\n",
            self.settings.command,
            smtgps_process::COMMIT,
            self.settings.out.join("configs").display(),
            started.elapsed().as_secs_f64(),
            self.settings.threads
        );
        if let Some(p) = partial {
            s.push_str(&format!("- **Partial**: {p}\n"));
        }
        s
    }
}

/// The seeds an experiment finished, and why it stopped early if it did.
pub(crate) struct Progress<T> {
    pub done: Vec<(u64, T)>,
    pub partial: Option<String>,
}

/// Runs `per_seed` for seeds 1..=n, stopping at Ctrl-C (or a failure) with what was done.
pub(crate) fn over_seeds<T>(
    n: u64,
    mut per_seed: impl FnMut(u64) -> anyhow::Result<T>,
) -> Progress<T> {
    let mut done = Vec::new();
    for seed in 1..=n {
        match per_seed(seed) {
            Ok(t) => done.push((seed, t)),
            Err(e) => {
                let why = if is_shutdown() {
                    format!(
                        "interrupted at seed {seed} ({e:#}); {} of {n} seeds done",
                        done.len()
                    )
                } else {
                    format!(
                        "seed {seed} failed: {e:#}; {} of {n} seeds done",
                        done.len()
                    )
                };
                return Progress {
                    done,
                    partial: Some(why),
                };
            }
        }
    }
    Progress {
        done,
        partial: None,
    }
}

/// Runs the chosen experiments; returns an error if any was partial.
pub fn run(settings: Settings) -> anyhow::Result<()> {
    smtgps_process::worker::install_ctrlc()?;
    let which = settings.which;
    let all = which == Which::All;
    let s = &settings;
    let units = |w: Which| -> u64 {
        match w {
            Which::Table2 => s.seeds + 2 * s.ddpg_seeds(),
            Which::Table3 => 4 * s.peg_seeds,
            Which::Fig4 => 2 * s.peg_seeds * 5,
            Which::Fig5 => 2 * s.peg_seeds,
            Which::Retention => 2 * (s.seeds + s.peg_seeds),
            Which::All => 0,
        }
    };
    let chosen: Vec<Which> = if all {
        vec![
            Which::Fig4,
            Which::Fig5,
            Which::Table3,
            Which::Table2,
            Which::Retention,
        ]
    } else {
        vec![which]
    };
    let bar = ProgressBar::new(chosen.iter().map(|w| units(*w)).sum());
    bar.set_style(
        ProgressStyle::with_template("[{elapsed_precise}] {bar:30} {pos}/{len} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    std::fs::create_dir_all(&settings.out).with_context(|| settings.out.display().to_string())?;
    let job = Job { settings, bar };
    let mut partial = Vec::new();
    for w in chosen {
        if is_shutdown() {
            partial.push(format!("{w:?}: not started (interrupted)"));
            continue;
        }
        let r = match w {
            Which::Table2 => table2::run(&job),
            Which::Table3 => table3::run(&job),
            Which::Fig4 => fig4::run(&job),
            Which::Fig5 => fig5::run(&job),
            Which::Retention => retention::run(&job),
            Which::All => Ok(None),
        }?;
        if let Some(p) = r {
            partial.push(format!("{w:?}: {p}"));
        }
    }
    job.bar.finish_and_clear();
    if partial.is_empty() {
        println!(
            "smtgps experiment: written into {}",
            job.settings.out.display()
        );
        Ok(())
    } else {
        anyhow::bail!(
            "partial results written into {}: {}",
            job.settings.out.display(),
            partial.join("; ")
        )
    }
}
