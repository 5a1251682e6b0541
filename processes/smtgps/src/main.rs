//! `smtgps`: the command a user runs from a shell.
//!
//! - `smtgps run <config> [--run NAME] [--samplers N] [--out DIR] [--seed S]`: the main job, SMT-GPS
//!   (Algorithm 2) through the worker processes (see the `smtgps_supervisor` library docs);
//!   writes `runs/<run name>/` (config.toml, results.md, results.csv, timings.md).
//! - `smtgps bench <config> [--repeat n] [--samplers N]`: the pipeline's wall time, stage times
//!   and how many computations ran at once.
//! - `smtgps status --run NAME [--out DIR]`: a run's live view.
//! - `smtgps sampler --run NAME [--out DIR] [--config FILE]`: one more sampler process joins a
//!   running job (with --config: from another host, over `smtgps tunnel`).
//! - `smtgps task add --run NAME [--out DIR] VALUES…`: a new task condition for a running job.
//! - `smtgps list`: the jobs running on this host.
//! - `smtgps clean`: removes what dead runs left behind.
//! - `smtgps tap --run NAME -o FILE (--channels a,b | --all) [--wait S]`: records a live run's
//!   channels into an MCAP file until the run ends or Ctrl-C.
//! - `smtgps mcap info FILE`: an MCAP file's channels, message counts, time span and lost count.
//! - `smtgps ddpg <config> [--seed S] [--out DIR]`: the DDPG baseline on the pendulum.
//! - `smtgps ilqr <config> [--condition i]`: the trajectory-centric loop alone, in-process.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{ArgGroup, Parser, Subcommand};
use smtgps_shared::config::{Config, Override};

mod ddpg_cmd;
mod ilqr_cmd;
mod mdgps_cmd;

#[derive(Parser)]
#[command(
    name = "smtgps",
    version,
    about = "Sequential Multi-Task Guided Policy Search"
)]
struct Cli {
    /// The iceoryx2 domain to work in (also SMTGPS_DOMAIN): processes of two domains do not
    /// see each other's shared memory, as if on two hosts; `smtgps tunnel` joins them.
    #[arg(long, global = true, value_name = "NAME")]
    domain: Option<String>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the main job (SMT-GPS through the worker processes) on a config file, e.g.
    /// configs/pendulum.toml. The workers (smtgps-sampler, smtgps-dynamics-fitter, smtgps-ilqr,
    /// smtgps-ewc-learner) must be next to this executable: `cargo build --release --workspace`.
    #[command(
        after_help = "Example: smtgps run configs/pendulum.toml --seed 2 --run pend-s2\n         smtgps run configs/peg.toml --set policy.ewc_lambda=10 --set pipeline.samplers=3"
    )]
    Run {
        /// The experiment's config file.
        config: PathBuf,
        /// Override one key of the config (repeatable), e.g. --set policy.ewc_lambda=10; the
        /// run directory's config.toml is the resolved config.
        #[arg(long = "set", value_name = "SECTION.KEY=VALUE", value_parser = parse_set)]
        set: Vec<Override>,
        /// The run name (default: run.name of the config); scopes the shared-memory services.
        #[arg(long)]
        run: Option<String>,
        /// Sampler processes (default: pipeline.samplers of the config).
        #[arg(long)]
        samplers: Option<usize>,
        /// The run directory (default: runs/RUN, RUN the run name).
        #[arg(long)]
        out: Option<PathBuf>,
        /// The run's seed (overrides run.seed; policy.seed stays the config's).
        #[arg(long)]
        seed: Option<u64>,
        /// Continue the run in its directory from its last checkpoint (learner-after-taskN.bin)
        /// and the results of the tasks before it (MDGPS: after its last whole iteration in
        /// mdgps.csv, from the workers' *-after-iterationN.bin); the same config and seed give
        /// the results of an uninterrupted run.
        #[arg(long)]
        resume: bool,
    },
    /// Benchmark the pipeline: run the main job `--repeat` times (scratch run directories) and
    /// print the wall time, the stage times and how many computations ran at once.
    #[command(after_help = "Example: smtgps bench configs/peg.toml --repeat 3 --samplers 2")]
    Bench {
        /// The experiment's config file.
        config: PathBuf,
        /// Runs.
        #[arg(long, default_value_t = 3)]
        repeat: usize,
        /// Sampler processes (default: pipeline.samplers of the config).
        #[arg(long)]
        samplers: Option<usize>,
    },
    /// List the smtgps jobs running on this host, with their processes and pids.
    #[command(after_help = "Example: smtgps list")]
    List,
    /// Remove what dead runs left behind: the iceoryx2 resources of dead processes' nodes and
    /// the unheld run-name locks; says what it removed.
    #[command(after_help = "Example: smtgps clean")]
    Clean,
    /// Show a run's live status: its task and last iteration (mean cost, goal error,
    /// successes), and each worker with its pid, the age of its last heartbeat and its restarts.
    #[command(after_help = "Example: smtgps status --run default")]
    Status {
        /// The run name (its directory is runs/RUN unless --out says otherwise).
        #[arg(long)]
        run: String,
        /// The run directory.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Start one more sampler process that joins a running job: it gets a share of the rollouts
    /// from the next request on; stopping it (Ctrl-C, kill -9) costs only speed. The results
    /// equal the undisturbed run's.
    ///
    /// On another host (or iceoryx2 domain), with a tunnel on each side, give --config the run
    /// directory's config.toml copied from the run's host: the sampler then joins over the
    /// tunnel.
    #[command(
        after_help = "Example: smtgps sampler --run default\n         smtgps sampler --run default --config run-config.toml   (from another host, over smtgps tunnel)"
    )]
    Sampler {
        /// The running job's run name.
        #[arg(long)]
        run: String,
        /// Its run directory (default: runs/RUN); for a sampler joining from another host, where
        /// it writes its own statistics.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Join from another host or domain, over a tunnel: the run's config (its run
        /// directory's config.toml, copied here).
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Join this host's iceoryx2 domain to another host's over Zenoh, for one run's services
    /// (smtgps/RUN/*): samplers there then serve the run here. Run one on each host. Needs the
    /// build with the `remote` feature (README: Samplers on other machines). The link assumes
    /// trusted peers and a trusted network.
    #[command(
        after_help = "Example: smtgps tunnel --run default --listen tcp/0.0.0.0:7447        (the run's host)\n         smtgps tunnel --run default --connect tcp/10.0.0.1:7447     (the sampler's host)"
    )]
    Tunnel {
        /// The run whose services cross.
        #[arg(long)]
        run: String,
        /// A Zenoh config file (JSON5); --connect and --listen are added to it.
        #[arg(long, value_name = "PATH")]
        zenoh_config: Option<PathBuf>,
        /// A Zenoh endpoint to connect to (repeatable), e.g. tcp/10.0.0.1:7447.
        #[arg(long, value_name = "ENDPOINT")]
        connect: Vec<String>,
        /// A Zenoh endpoint to listen on (repeatable), e.g. tcp/0.0.0.0:7447.
        #[arg(long, value_name = "ENDPOINT")]
        listen: Vec<String>,
        /// Milliseconds between two rounds of propagation.
        #[arg(long, value_name = "MS", default_value_t = 1)]
        poll: u64,
        /// Print the iceoryx2 config file for running iceoryx2's own `iox2-link-tunnel-zenoh`
        /// instead (this domain, and mirrors with every channel's limits), and exit. Needs no
        /// `remote` build.
        #[arg(long)]
        iceoryx2_config: bool,
    },
    /// Record a live run's channels into an MCAP file (like `ros2 bag record`) until the run
    /// ends or Ctrl-C; the file is finished either way. Prints what it recorded and lost.
    #[command(
        group(ArgGroup::new("which").required(true).args(["channels", "all"])),
        after_help = "Example: smtgps tap --run pend-s2 --all -o pend-s2.mcap\n\
                      Channels: task, rollout-request, control, trajectory, dynamics, controller, \
                      policy, fisher, policy-linearisation, heartbeat"
    )]
    Tap {
        /// The run name (see `smtgps list`).
        #[arg(long)]
        run: String,
        /// The MCAP file to write (it must not exist).
        #[arg(short = 'o', long = "output")]
        output: PathBuf,
        /// The channels to record, comma-separated.
        #[arg(long, value_delimiter = ',')]
        channels: Vec<String>,
        /// Record every channel.
        #[arg(long)]
        all: bool,
        /// Wait up to this many seconds for the run to start (to start the tap first).
        #[arg(long, value_name = "SECONDS", default_value_t = 0)]
        wait: u64,
    },
    /// Show or check a config file: the resolved config (every key, its value and where it
    /// came from), or whether it loads.
    #[command(subcommand)]
    Config(ConfigCommand),
    /// Change a running job's tasks.
    Task {
        #[command(subcommand)]
        command: TaskCommand,
    },
    /// Read MCAP files written by `smtgps tap`.
    Mcap {
        #[command(subcommand)]
        command: McapCommand,
    },
    /// Run the DDPG baseline (the paper's model-free comparison) on the pendulum tasks in
    /// sequence, every transition replayed; writes its learning curve and evaluations into
    /// runs/RUN.
    #[command(after_help = "Example: smtgps ddpg configs/pendulum-ddpg.toml --seed 2")]
    Ddpg {
        /// The DDPG experiment's config file.
        config: PathBuf,
        /// The seed (overrides ddpg.seed).
        #[arg(long)]
        seed: Option<u64>,
        /// The run directory (default: runs/RUN, RUN the config's run.name).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Run the MDGPS batch baseline in-process: every condition of the config from the start,
    /// each iteration sampling every local controller, training the policy on all of them and
    /// taking each C-step against the policy's linearisation (KL-bounded with the step size
    /// adapted, or by `[ilqr] step_rule = "best-eta"`);
    /// writes mdgps.csv, results.md and the trained policy into runs/RUN-mdgps.
    #[command(after_help = "Example: smtgps mdgps configs/peg.toml --seed 2")]
    Mdgps {
        /// The experiment's config file.
        config: PathBuf,
        /// The seed (overrides run.seed).
        #[arg(long)]
        seed: Option<u64>,
        /// The run directory (default: runs/RUN-mdgps).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Iterations (default: mdgps.iterations, else ilqr.max_iterations).
        #[arg(long)]
        iterations: Option<usize>,
        /// Adam steps per S-step (default: mdgps.policy_steps, 2000).
        #[arg(long)]
        policy_steps: Option<usize>,
        /// The tasks in sequence instead (SMT-GPS with MDGPS's coupled C-step): each task's
        /// condition alone, the S-steps with the EWC term of the earlier tasks, a checkpoint
        /// and an evaluation on every task so far after each.
        #[arg(long)]
        sequential: bool,
    },
    /// Regenerate the paper's results: Table II (pendulum, DDPG vs SMT-GPS), Table III (peg,
    /// held-out positions), Fig. 4 (peg, SMT-GPS vs Policy1 around the training conditions),
    /// Fig. 5 (peg, Fisher differences), or all. Each writes CSV, markdown beside the paper's
    /// numbers, SVG figures and its provenance into OUT/<experiment>/; the runs it makes live in
    /// OUT/runs/ and are reused when complete. Ctrl-C leaves partial, readable outputs.
    #[command(after_help = "Example: smtgps experiment fig4 --out results")]
    Experiment(smtgps_experiments::Settings),
    /// Run the trajectory-centric loop (sample, fit, LQR step) on each task condition alone.
    #[command(after_help = "Example: smtgps ilqr configs/pendulum.toml --condition 1")]
    Ilqr {
        /// The experiment's config file.
        config: PathBuf,
        /// Only this condition (an index into env.conditions).
        #[arg(long)]
        condition: Option<usize>,
    },
    /// Export a run's trained policy (learner-after-taskN.bin) as an F64 safetensors file that
    /// numpy and gymnasium can run (scripts/gym_eval.py): the MLP's layers, the input
    /// normalisation, the policy variance, the action limits and the run's metadata.
    #[command(
        after_help = "Example: smtgps export runs/default -o pendulum.safetensors\n\
                      Then: python3 scripts/gym_eval.py pendulum.safetensors"
    )]
    Export {
        /// The run directory (holding config.toml and learner-after-taskK.bin).
        run: PathBuf,
        /// The policy after task N (1-based, as in the file names; default: the last there).
        #[arg(long, value_name = "N")]
        task: Option<usize>,
        /// The file to write (replaced if it exists).
        #[arg(short = 'o', long = "output")]
        output: PathBuf,
    },
    /// Print the retention matrix of finished runs (after task j, which of tasks 1..j the
    /// policy alone holds), one line per run, with ACC, BWT, the lower triangle and the causes
    /// of the failures, then their totals: e.g. over the run directories of several seeds.
    #[command(after_help = "Example: smtgps retention runs/pend-s1 runs/pend-s2 runs/pend-s3")]
    Retention {
        /// Run directories (each with its results.csv).
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
    },
}

#[derive(Subcommand)]
enum ConfigCommand {
    /// Print the resolved config: every key, its value and where it came from (the built-in
    /// default, the file or --set), as TOML that `smtgps run` takes as it is.
    #[command(
        after_help = "Example: smtgps config show configs/peg.toml --set policy.ewc_lambda=10"
    )]
    Show {
        /// The config file.
        file: PathBuf,
        /// Override one key (repeatable), as `smtgps run --set` does.
        #[arg(long = "set", value_name = "SECTION.KEY=VALUE", value_parser = parse_set)]
        set: Vec<Override>,
    },
    /// Check a config file (with any --set): every key known, every value in range.
    #[command(after_help = "Example: smtgps config check configs/pendulum.toml")]
    Check {
        /// The config file.
        file: PathBuf,
        /// Override one key (repeatable), as `smtgps run --set` does.
        #[arg(long = "set", value_name = "SECTION.KEY=VALUE", value_parser = parse_set)]
        set: Vec<Override>,
    },
}

/// Whether `file` is a DDPG baseline file (it has a `[ddpg]` table).
fn is_ddpg_file(file: &std::path::Path) -> bool {
    std::fs::read_to_string(file)
        .ok()
        .and_then(|t| t.parse::<toml_edit::DocumentMut>().ok())
        .is_some_and(|d| d.contains_key("ddpg"))
}

/// clap's parser of one `--set section.key=value`.
fn parse_set(arg: &str) -> Result<Override, String> {
    Override::parse(arg)
}

/// `smtgps config show|check`.
fn config_main(c: ConfigCommand) -> anyhow::Result<()> {
    let (ConfigCommand::Show { file, .. } | ConfigCommand::Check { file, .. }) = &c;
    if is_ddpg_file(file) {
        // The DDPG baseline's file has its own format, every key written out.
        let e = smtgps_shared::baseline::ddpg::DdpgExperiment::load(file)
            .map_err(anyhow::Error::msg)?;
        if matches!(c, ConfigCommand::Show { .. }) {
            anyhow::bail!(
                "{}: a DDPG baseline file (`smtgps ddpg`) names every key itself: it is its own resolved config",
                file.display()
            );
        }
        println!(
            "{}: ok (the DDPG baseline, {} tasks)",
            file.display(),
            e.run.task_order.len()
        );
        return Ok(());
    }
    match c {
        ConfigCommand::Show { file, set } => {
            let (_, text) = Config::load_resolved(&file, &set)?;
            print!("{text}");
        }
        ConfigCommand::Check { file, set } => {
            let (config, _) = Config::load_resolved(&file, &set)?;
            println!(
                "{}: ok ({}, {} tasks, seed {})",
                file.display(),
                config.environment(),
                config.run().task_order.len(),
                config.run().seed
            );
        }
    }
    Ok(())
}

#[derive(Subcommand)]
enum TaskCommand {
    /// Queue a new task condition into a running job, in `env.conditions`' units (the
    /// pendulum: θ0 / π and θ̇0; the peg: the base offset x, y in m). It is checked as a config
    /// value, learned after the tasks before it, and evaluated with the rest.
    #[command(after_help = "Example: smtgps task add --run default 0.6 0.0")]
    Add {
        /// The running job's run name.
        #[arg(long)]
        run: String,
        /// Its run directory (default: runs/RUN).
        #[arg(long)]
        out: Option<PathBuf>,
        /// The condition's values.
        #[arg(required = true, allow_negative_numbers = true)]
        values: Vec<f64>,
    },
}

#[derive(Subcommand)]
enum McapCommand {
    /// Summarise an MCAP file: its channels, message counts, time span, and the tap's counts
    /// of lost and rejected messages.
    #[command(after_help = "Example: smtgps mcap info pend-s2.mcap")]
    Info {
        /// The MCAP file.
        file: PathBuf,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if let Some(d) = &cli.domain {
        if let Err(e) = smtgps_wire::domain::check_name(d) {
            eprintln!("error: --domain: {e}");
            return ExitCode::FAILURE;
        }
        // Read by this process's first node and inherited by every worker it spawns. Set
        // before any thread starts (clap has parsed; nothing else runs yet).
        // SAFETY: single-threaded at this point.
        unsafe { std::env::set_var(smtgps_wire::domain::DOMAIN_ENV, d) };
    }
    let result = match cli.command {
        Command::Run {
            config,
            set,
            run,
            samplers,
            out,
            seed,
            resume,
        } => run_main(smtgps_supervisor::RunOptions {
            config,
            run,
            samplers,
            out,
            seed,
            set,
            bin_dir: None,
            resume,
        }),
        Command::Config(c) => config_main(c),
        Command::Bench {
            config,
            repeat,
            samplers,
        } => bench_main(config, repeat, samplers),
        Command::Retention { dirs } => retention_main(&dirs),
        Command::Export { run, task, output } => {
            smtgps_outputs::export::export(&run, task, &output)
                .map(|e| println!("{}", e.line()))
                .map_err(|e| anyhow::anyhow!("{e}"))
        }
        Command::List => {
            print!(
                "{}",
                smtgps_process::jobs::list_text(&smtgps_process::jobs::live_runs())
            );
            Ok(())
        }
        Command::Status { run, out } => status_main(&run, out),
        Command::Sampler { run, out, config } => sampler_main(&run, out, config),
        Command::Tunnel {
            iceoryx2_config: true,
            ..
        } => iceoryx2_config_main(),
        Command::Tunnel {
            run,
            zenoh_config,
            connect,
            listen,
            poll,
            iceoryx2_config: false,
        } => tunnel_main(run, zenoh_config, connect, listen, poll),
        Command::Clean => smtgps_process::jobs::clean()
            .map(|r| print!("{}", r.text()))
            .map_err(flat),
        Command::Tap {
            run,
            output,
            channels,
            all,
            wait,
        } => tap_main(run, output, &channels, all, wait),
        Command::Task {
            command: TaskCommand::Add { run, out, values },
        } => task_add_main(&run, out, &values),
        Command::Mcap {
            command: McapCommand::Info { file },
        } => smtgps_tap::info_file(&file)
            .map(|i| print!("{}", i.text(&file.display().to_string())))
            .map_err(tap_flat),
        Command::Ddpg { config, seed, out } => ddpg_cmd::run(&config, seed, out),
        Command::Mdgps {
            config,
            seed,
            out,
            iterations,
            policy_steps,
            sequential,
        } => mdgps_cmd::run(&config, seed, out, iterations, policy_steps, sequential),
        Command::Experiment(mut settings) => {
            // The command as the user would type it (not the binary's path on this machine):
            // the build's commit names the binary in the provenance.
            settings.command = std::iter::once("smtgps".to_string())
                .chain(std::env::args().skip(1))
                .collect::<Vec<_>>()
                .join(" ");
            smtgps_experiments::run(settings)
        }
        Command::Ilqr { config, condition } => match ilqr_cmd::run(&config, condition) {
            Ok(true) => Ok(()),
            Ok(false) => Err(anyhow::anyhow!("some conditions were not solved")),
            Err(e) => Err(e),
        },
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            // Stopped by a signal: 128 + its number, as shells expect (130 after Ctrl-C).
            match smtgps_process::shutdown_signal().and_then(|s| u8::try_from(128 + s).ok()) {
                Some(code) => ExitCode::from(code),
                None => ExitCode::FAILURE,
            }
        }
    }
}

/// A [`smtgps_process::ProcessError`] as one message: its text already includes its cause, which
/// `{:#}` would print a second time.
fn flat(e: smtgps_process::ProcessError) -> anyhow::Error {
    anyhow::anyhow!("{e}")
}

/// A [`smtgps_tap::TapError`] as one message (see [`flat`]).
fn tap_flat(e: smtgps_tap::TapError) -> anyhow::Error {
    anyhow::anyhow!("{e}")
}

fn tap_main(
    run: String,
    output: PathBuf,
    channels: &[String],
    all: bool,
    wait: u64,
) -> anyhow::Result<()> {
    use smtgps_tap as tap;
    let channels = tap::parse_channels(channels, all).map_err(tap_flat)?;
    smtgps_process::install_ctrlc()?;
    let opts = tap::TapOptions {
        run,
        output,
        channels,
        wait: std::time::Duration::from_secs(wait),
    };
    let summary = tap::tap(&opts, &smtgps_process::is_shutdown).map_err(tap_flat)?;
    println!("{}", summary.line());
    Ok(())
}

fn status_main(run: &str, out: Option<PathBuf>) -> anyhow::Result<()> {
    use smtgps_process::jobs;
    use smtgps_supervisor::status;
    let dir = out.unwrap_or_else(|| PathBuf::from("runs").join(run));
    let s = status::read_status(&dir).map_err(|e| {
        anyhow::anyhow!("{e}\n(no status of run '{run}' in {}: is the name right, or was it started with --out?)", dir.display())
    })?;
    let live = jobs::live_runs().contains_key(run);
    print!("{}", s.text(live, status::unix_ms()));
    Ok(())
}

fn task_add_main(run: &str, out: Option<PathBuf>, values: &[f64]) -> anyhow::Result<()> {
    use smtgps_process::jobs;
    use smtgps_supervisor::task_add;
    let dir = out.unwrap_or_else(|| PathBuf::from("runs").join(run));
    let live = jobs::live_runs().contains_key(run);
    let added = task_add::add(run, &dir, live, values).map_err(flat)?;
    println!(
        "smtgps: condition {values:?} queued into run '{run}' as condition {} (task {}); it is learned after the tasks before it",
        added.condition, added.task
    );
    Ok(())
}

fn iceoryx2_config_main() -> anyhow::Result<()> {
    let config = smtgps_wire::domain::tunnel_config().map_err(|e| anyhow::anyhow!("{e}"))?;
    let text = toml::to_string(&config)
        .map_err(|e| anyhow::anyhow!("the iceoryx2 config does not serialise: {e}"))?;
    print!(
        "# iceoryx2 config for `iox2-link-tunnel-zenoh` beside smtgps ({}): save it as\n\
         # config/iceoryx2.toml in the directory the tunnel starts in (or\n\
         # ~/.config/iceoryx2/iceoryx2.toml); written by `smtgps tunnel --iceoryx2-config`.\n{text}",
        smtgps_wire::domain::current().map_or("the default domain".to_string(), |d| format!(
            "domain '{d}'"
        ))
    );
    Ok(())
}

#[cfg(feature = "remote")]
fn tunnel_main(
    run: String,
    zenoh_config: Option<PathBuf>,
    connect: Vec<String>,
    listen: Vec<String>,
    poll_ms: u64,
) -> anyhow::Result<()> {
    smtgps_process::install_ctrlc()?;
    let opts = smtgps_supervisor::tunnel::TunnelOptions {
        run,
        zenoh_config,
        connect,
        listen,
        poll_ms,
    };
    smtgps_supervisor::tunnel::run(&opts).map_err(flat)
}

#[cfg(not(feature = "remote"))]
fn tunnel_main(
    _run: String,
    _zenoh_config: Option<PathBuf>,
    _connect: Vec<String>,
    _listen: Vec<String>,
    _poll_ms: u64,
) -> anyhow::Result<()> {
    anyhow::bail!(
        "this smtgps was built without the `remote` feature; build it with \
         `cargo build --release --workspace --features smtgps/remote` (about 12 \
         minutes more: zenoh)"
    )
}

fn sampler_main(run: &str, out: Option<PathBuf>, config: Option<PathBuf>) -> anyhow::Result<()> {
    use smtgps_process::jobs;
    use smtgps_supervisor::attach;
    let dir = out.unwrap_or_else(|| PathBuf::from("runs").join(run));
    let plan = match config {
        Some(config) => {
            smtgps_process::install_ctrlc()?;
            std::fs::create_dir_all(&dir)
                .map_err(|e| flat(smtgps_process::ProcessError::io(dir.display(), e)))?;
            attach::plan_remote(run, &config, &dir, attach::JOIN_TIMEOUT).map_err(flat)?
        }
        None => {
            let live = jobs::live_runs().contains_key(run);
            attach::plan(run, &dir, live).map_err(flat)?
        }
    };
    Err(flat(attach::exec(&plan)))
}

fn run_main(opts: smtgps_supervisor::RunOptions) -> anyhow::Result<()> {
    smtgps_process::install_ctrlc()?;
    let s = smtgps_supervisor::run(&opts).map_err(flat)?;
    let ok = s
        .rows
        .last()
        .map(|r| r.global.iter().filter(|e| e.held).count())
        .unwrap_or(0);
    let failed = s.rows.iter().filter(|r| !r.solved).count();
    print!(
        "{}",
        smtgps_outputs::retention::Retention::of(&s.rows).text()
    );
    let held = if s.holds.is_empty() {
        String::new()
    } else {
        format!(
            "; it holds from {} of {} hold-test starts",
            s.holds.iter().filter(|h| h.held).count(),
            s.holds.len()
        )
    };
    let (learn, evaluate) = s.timings.learning_and_evaluation_steps();
    println!(
        "environment steps: {learn} to learn ({} a task), {evaluate} to evaluate; by phase: {}",
        learn / s.rows.len().max(1) as u64,
        s.timings
            .steps_by_phase()
            .iter()
            .map(|(p, n)| format!("{p} {n}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let per_task: Vec<u64> = s
        .rows
        .iter()
        .filter_map(|r| r.steps.map(|t| t.learning()))
        .collect();
    if !per_task.is_empty() {
        let counted: u64 = per_task.iter().sum();
        println!(
            "environment steps to learn, per task: {}{}",
            per_task
                .iter()
                .map(u64::to_string)
                .collect::<Vec<_>>()
                .join(" / "),
            if counted == learn {
                String::new()
            } else {
                format!(
                    " (they add up to {counted}, the workers' totals to {learn}: a resumed run's \
                     earlier tasks, or rollouts a killed worker took, are in one count only)"
                )
            }
        );
    }
    println!(
        "smtgps: {} tasks in {:.2} s; the global policy alone succeeds on {ok} of {} tasks (the hold test), the local controllers failed on {failed}{held}; results in {}",
        s.rows.len(),
        s.timings.total.as_secs_f64(),
        s.rows.len(),
        s.dir.display()
    );
    Ok(())
}

fn retention_main(dirs: &[PathBuf]) -> anyhow::Result<()> {
    use smtgps_outputs::retention::{Retention, table};
    let runs = dirs
        .iter()
        .map(|dir| Ok((dir.display().to_string(), Retention::load(dir)?)))
        .collect::<Result<Vec<_>, String>>()
        .map_err(anyhow::Error::msg)?;
    print!("{}", table(&runs));
    Ok(())
}

fn bench_main(config: PathBuf, repeat: usize, samplers: Option<usize>) -> anyhow::Result<()> {
    smtgps_process::install_ctrlc()?;
    let scratch = std::env::temp_dir().join(format!("smtgps-bench-{}", std::process::id()));
    let mut walls = Vec::new();
    let mut last = None;
    for i in 0..repeat.max(1) {
        let s = smtgps_supervisor::run(&smtgps_supervisor::RunOptions {
            config: config.clone(),
            run: Some(format!("bench-{}-{i}", std::process::id())),
            samplers,
            out: Some(scratch.join(i.to_string())),
            seed: None,
            set: Vec::new(),
            bin_dir: None,
            resume: false,
        })
        .map_err(flat)?;
        walls.push(s.timings.total.as_secs_f64());
        last = Some(s);
    }
    let _ = std::fs::remove_dir_all(&scratch);
    walls.sort_by(f64::total_cmp);
    let Some(s) = last else { return Ok(()) };
    let t = &s.timings;
    let n = samplers.unwrap_or_else(|| {
        smtgps_shared::config::Config::load(&config)
            .map(|c| c.pipeline().samplers)
            .unwrap_or(1)
    });
    println!(
        "pipeline on {}: {} tasks, {} run(s): wall time min {:.2} s, median {:.2} s",
        config.display(),
        s.rows.len(),
        walls.len(),
        walls[0],
        walls[walls.len() / 2]
    );
    println!(
        "last run: startup {:.0} ms, sampling {:.0} ms, fitting {:.0} ms, LQR {:.0} ms, collect {:.0} ms, training {:.0} ms, evaluation {:.0} ms",
        t.startup.as_secs_f64() * 1e3,
        t.sampling.as_secs_f64() * 1e3,
        t.fitting.as_secs_f64() * 1e3,
        t.lqr.as_secs_f64() * 1e3,
        t.collect.as_secs_f64() * 1e3,
        t.training.as_secs_f64() * 1e3,
        t.evaluation.as_secs_f64() * 1e3
    );
    println!(
        "last run: every worker's compute {:.2} s ({n} sampler(s)), {:.2}× the wall time (computations at once)",
        t.worker_compute().as_secs_f64(),
        t.busy_cores()
    );
    Ok(())
}
