//! Experiment configuration files (TOML).
//!
//! A file names its environment at the top (`environment = "pendulum"` or `"peg"`) and then
//! whatever differs from the built-in defaults, in the sections `[run]`, `[env]`, `[cost]`,
//! `[controller]`, `[search]`, `[ilqr]`, `[dynamics]`, `[policy]`, `[pipeline]`, `[mdgps]` and
//! `[model]`. Every key has its default in one place, its struct's `Default` (`[env]` and
//! `[cost]` per environment), taken through `#[serde(default)]`; docs/config.md lists them.
//! An unknown key is an error that names the nearest valid key, every value is range-checked,
//! and each error names the file and the key. `--set section.key=value` overrides a key
//! ([`Override`]); [`Config::resolved_toml`] writes the resolved config back with every key and
//! where its value came from (a run directory's `config.toml`).

use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use thiserror::Error;

use crate::cost::PendulumCostParams;
use crate::local::config::IlqrConfig;
use crate::local::search::SearchConfig;
use crate::model::dynamics::DynamicsConfig;
use crate::policy::PolicyConfig;
use mdgps::{MdgpsConfig, MdgpsOptions};
use smtgps_sim::params::{ParamError, non_negative, positive};
use smtgps_sim::peg::PegParams;
use smtgps_sim::pendulum::PendulumParams;

pub mod mdgps;
mod resolve;
pub use resolve::{Origin, Override, apply_overrides};

/// A configuration that could not be loaded.
#[derive(Debug, Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{file}: cannot read the config file: {source}")]
    Read {
        /// The file.
        file: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The file is not valid TOML, has an unknown key, lacks a key, or a value of the wrong type.
    #[error("{file}: {message}")]
    Parse {
        /// The file.
        file: PathBuf,
        /// The parser's message (it names the key and the line).
        message: String,
    },
    /// The top-level `environment` key is missing or names no known environment.
    #[error("{file}: {}", unknown_environment(found.as_deref()))]
    UnknownEnvironment {
        /// The file.
        file: PathBuf,
        /// What was there (None: missing).
        found: Option<String>,
    },
    /// A value is out of its allowed range.
    #[error("{file}: {key}{}: {expected}", if value.is_empty() { String::new() } else { format!(" = {value}") })]
    Invalid {
        /// The file.
        file: PathBuf,
        /// Dotted key, e.g. `env.dt`.
        key: String,
        /// The value as written.
        value: String,
        /// The rule it broke.
        expected: String,
    },
}

/// The words for a missing or unknown `environment`.
fn unknown_environment(found: Option<&str>) -> String {
    let fix = "set the top-level key `environment` to \"pendulum\" or \"peg\"";
    match found {
        None => format!("the top-level key `environment` is missing; {fix}"),
        Some(name) => format!("environment = \"{name}\" is not known; {fix}"),
    }
}

impl ConfigError {
    fn invalid(file: &Path, section: &str, e: ParamError) -> Self {
        ConfigError::Invalid {
            file: file.to_path_buf(),
            key: format!("{section}.{}", e.key),
            value: e.value,
            expected: e.expected,
        }
    }
}

/// `[run]`: what every experiment has.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// The run's name: it scopes shared-memory services (`smtgps/<name>/<channel>`) and names
    /// the run directory.
    pub name: String,
    /// Seed of every random stream of the run.
    pub seed: u64,
    /// The order in which the task conditions arrive: indices into `env.conditions` (left
    /// out: every condition, in the order of `env.conditions`).
    pub task_order: Vec<usize>,
}

impl Default for RunConfig {
    fn default() -> Self {
        Self {
            name: "default".to_string(),
            seed: 1,
            // Filled with every condition by `Config::parse` when the file leaves it out.
            task_order: Vec::new(),
        }
    }
}

impl RunConfig {
    fn validate(&self, conditions: usize) -> Result<(), ParamError> {
        // One rule for `run.name` and `--run` (the wire's `RunName` applies it too).
        if let Err(reason) = check_run_name(&self.name) {
            return Err(ParamError::new(
                "name",
                &self.name,
                format!(
                    "is not a run name ({reason}): use 1–64 of the characters A-Z a-z 0-9 . _ -"
                ),
            ));
        }
        if self.task_order.is_empty() {
            return Err(ParamError::new(
                "task_order",
                "[]",
                "needs at least one task",
            ));
        }
        for (i, &c) in self.task_order.iter().enumerate() {
            if c >= conditions {
                return Err(ParamError::new(
                    format!("task_order[{i}]"),
                    c,
                    format!("must index env.conditions (0..{conditions})"),
                ));
            }
        }
        Ok(())
    }
}

/// `[controller]`: the initial local controller, by `kind` (left out: `zero` with
/// `init_var = 1`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum ControllerConfig {
    /// K = 0, k = 0, C = init_var · I.
    Zero {
        /// Variance of the controller's noise (left out: 1).
        #[serde(default = "unit_variance")]
        init_var: f64,
    },
    /// [GPS] `init_lqr`: the LQR holding x0 under guessed dynamics q' = q + dt q̇ + dt² G u.
    GuessedDynamics {
        /// Variance scale of the controller (left out: 1).
        #[serde(default = "unit_variance")]
        init_var: f64,
        /// Per-joint gains G (one per action dimension).
        gains: Vec<f64>,
        /// Stiffness on the joint angles.
        stiffness: f64,
        /// Relative stiffness on the joint velocities.
        stiffness_vel: f64,
        /// Multiplier of the cost at the last step.
        final_weight: f64,
    },
}

impl Default for ControllerConfig {
    fn default() -> Self {
        ControllerConfig::Zero {
            init_var: unit_variance(),
        }
    }
}

/// `init_var`'s default.
fn unit_variance() -> f64 {
    1.0
}

impl ControllerConfig {
    fn validate(&self, du: usize) -> Result<(), ParamError> {
        match self {
            ControllerConfig::Zero { init_var } => positive("init_var", *init_var),
            ControllerConfig::GuessedDynamics {
                init_var,
                gains,
                stiffness,
                stiffness_vel,
                final_weight,
            } => {
                positive("init_var", *init_var)?;
                if gains.len() != du {
                    return Err(ParamError::new(
                        "gains",
                        format!("{} entries", gains.len()),
                        format!("needs one gain per action dimension (dU = {du})"),
                    ));
                }
                for (i, g) in gains.iter().enumerate() {
                    positive(&format!("gains[{i}]"), *g)?;
                }
                positive("stiffness", *stiffness)?;
                non_negative("stiffness_vel", *stiffness_vel)?;
                positive("final_weight", *final_weight)
            }
        }
    }
}

/// Checks `[policy]` (a [`PolicyConfig`]); the error names the key.
fn validate_policy(p: &PolicyConfig) -> Result<(), ParamError> {
    if p.steps_per_task == 0 {
        return Err(ParamError::new("steps_per_task", 0, "must be >= 1"));
    }
    p.validate().map_err(|e| match e {
        // The learner says "= <value>, expected <rule>" or "<what it has>".
        crate::policy::PolicyError::Config { field, reason } => {
            match reason.strip_prefix("= ").and_then(|r| r.split_once(", ")) {
                Some((value, rule)) => ParamError::new(field, value, rule.to_string()),
                None => ParamError::new(field, "", reason),
            }
        }
        other => ParamError::new("policy", "", other.to_string()),
    })
}

/// `[pipeline]`: the processes of `smtgps run` and the timeouts of their protocol.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PipelineConfig {
    /// Sampler processes (1 ..= 12); results do not depend on it.
    pub samplers: usize,
    /// Extra rollouts of a task's successful local controller collected into D_m (sample indices
    /// N .. N + collect_samples of the successful iteration); 0: only the iteration's N.
    pub collect_samples: usize,
    /// Multiplier of the controller's noise in those extra rollouts (1: the controller's own
    /// covariance). Larger values spread D_m over a tube around the local controller's path
    /// while the controller keeps steering, so every visited state is labelled on the
    /// controller's own clock (noise injected into the supervisor, DART; Laskey et al. 2017).
    pub collect_noise: f64,
    /// Copies of D_m's states displaced across the samples' tube and labelled by the local
    /// controller's feedback K_t (`TaskData::tube_displaced`; 0: none, the paper's D_m). They
    /// cost no environment step.
    pub tube_copies: usize,
    /// Multiplier of the samples' own deviation from their mean that displaces those copies.
    pub tube_scale: f64,
    /// Rollouts of the global policy with its own noise per task in each evaluation, beside
    /// the noiseless one (the paper's 50; 0: noiseless only). Their success rate, mean cost and
    /// mean final error go into the results.
    pub noisy_evaluations: usize,
    /// Starts of the hold test, in `env.conditions`' units: after the last task the global
    /// policy alone is rolled out noiselessly from each, and holds when every state of the
    /// horizon passes the success test ([]: no hold test).
    pub hold_starts: Vec<[f64; 2]>,
    /// Rollouts not answered within this many ms are requested again.
    pub request_timeout_ms: u64,
    /// A fit, LQR step or training whose result does not arrive within this many ms (counted
    /// while its worker does not report itself busy) is asked for again (the go-ahead and the
    /// inputs re-sent; duplicates are ignored).
    pub stage_timeout_ms: u64,
    /// Every process sends a heartbeat this often (ms).
    pub heartbeat_ms: u64,
    /// A worker without a heartbeat for this many ms is reported dead and the run stops.
    pub heartbeat_timeout_ms: u64,
    /// How long the supervisor waits for every worker's first heartbeat (ms).
    pub startup_timeout_ms: u64,
    /// Restarts a run survives: of each sampler instance (the sampler alone is restarted), and
    /// of the whole run (a lost dynamics-fitter, ilqr or ewc-learner, or the last sampler:
    /// every worker restarts on a new epoch and the run resumes from its last checkpoint, the
    /// current task redone). Past it the run stops, resumable with `smtgps run --resume`.
    pub max_restarts: usize,
    /// Wait before each restart (ms).
    pub restart_backoff_ms: u64,
    /// Threads each process's maths may use (1 ..= 64; left out: 1). The results are the same
    /// for any count: only work split into parts computed as on one thread is spread (the
    /// dynamics prior's EM over its clusters, the fit over its time steps).
    pub threads: usize,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            samplers: 2,
            collect_samples: 60,
            collect_noise: 1.0,
            tube_copies: 0,
            tube_scale: 1.0,
            noisy_evaluations: 50,
            hold_starts: Vec::new(),
            request_timeout_ms: 2000,
            stage_timeout_ms: 1000,
            heartbeat_ms: 100,
            heartbeat_timeout_ms: 5000,
            startup_timeout_ms: 10_000,
            max_restarts: 3,
            restart_backoff_ms: 200,
            threads: 1,
        }
    }
}

impl PipelineConfig {
    /// D_m's tube copies.
    pub fn tube(&self) -> crate::policy::Tube {
        crate::policy::Tube {
            copies: self.tube_copies,
            scale: self.tube_scale,
        }
    }

    fn validate(&self) -> Result<(), ParamError> {
        let max = MAX_SAMPLERS;
        if self.samplers == 0 || self.samplers > max {
            return Err(ParamError::new(
                "samplers",
                self.samplers,
                format!("must be in 1..={max}"),
            ));
        }
        for (key, v) in [
            ("request_timeout_ms", self.request_timeout_ms),
            ("stage_timeout_ms", self.stage_timeout_ms),
            ("heartbeat_ms", self.heartbeat_ms),
            ("heartbeat_timeout_ms", self.heartbeat_timeout_ms),
            ("startup_timeout_ms", self.startup_timeout_ms),
        ] {
            if v == 0 {
                return Err(ParamError::new(key, 0, "must be >= 1"));
            }
        }
        if self.threads == 0 || self.threads > 64 {
            return Err(ParamError::new(
                "threads",
                self.threads,
                "must be in 1..=64",
            ));
        }
        if !(self.collect_noise.is_finite() && self.collect_noise >= 0.0) {
            return Err(ParamError::new(
                "collect_noise",
                self.collect_noise,
                "must be a finite number >= 0",
            ));
        }
        if !(self.tube_scale.is_finite() && self.tube_scale >= 0.0) {
            return Err(ParamError::new(
                "tube_scale",
                self.tube_scale,
                "must be a finite number >= 0",
            ));
        }
        if let Some(bad) = self.hold_starts.iter().flatten().find(|v| !v.is_finite()) {
            return Err(ParamError::new(
                "hold_starts",
                bad,
                "must hold finite numbers",
            ));
        }
        if self.heartbeat_timeout_ms <= 2 * self.heartbeat_ms {
            return Err(ParamError::new(
                "heartbeat_timeout_ms",
                self.heartbeat_timeout_ms,
                format!("must be > 2 × heartbeat_ms ({})", 2 * self.heartbeat_ms),
            ));
        }
        Ok(())
    }
}

/// The peg cost of eq. 19 (its weights are defined with the cost; re-exported here).
pub use crate::cost::PegCostParams;

/// One experiment file: the sections every experiment has, around its environment's `[env]`
/// (parameters `E`) and `[cost]` (weights `C`). Only `environment` is required: a section or
/// key left out takes its default (each struct's `Default`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Experiment<E: Default, C: Default> {
    /// The environment's name, "pendulum" or "peg".
    pub environment: String,
    /// `[run]`.
    #[serde(default)]
    pub run: RunConfig,
    /// `[env]`.
    #[serde(default)]
    pub env: E,
    /// `[cost]`.
    #[serde(default)]
    pub cost: C,
    /// `[controller]`.
    #[serde(default)]
    pub controller: ControllerConfig,
    /// `[search]`: the global search before the local optimiser.
    #[serde(default)]
    pub search: SearchConfig,
    /// `[ilqr]`.
    #[serde(default)]
    pub ilqr: IlqrConfig,
    /// `[dynamics]`.
    #[serde(default)]
    pub dynamics: DynamicsConfig,
    /// `[policy]`.
    #[serde(default)]
    pub policy: PolicyConfig,
    /// `[pipeline]`.
    #[serde(default)]
    pub pipeline: PipelineConfig,
    /// `[mdgps]`: Algorithm 1's own settings.
    #[serde(default)]
    pub mdgps: MdgpsConfig,
    /// `[model]`: the learned-model teacher of `[search] kind = "model"`.
    #[serde(default)]
    pub model: crate::local::teacher::ModelConfig,
}

impl<E: Default, C: Default> Experiment<E, C> {
    /// Validates the sections every experiment has, for dU actions and `conditions` task
    /// conditions; the error names the file and the key.
    fn validate_common(
        &self,
        file: &Path,
        du: usize,
        conditions: usize,
    ) -> Result<(), ConfigError> {
        let inv = |section: &'static str| move |e| ConfigError::invalid(file, section, e);
        self.controller.validate(du).map_err(inv("controller"))?;
        self.search.validate().map_err(inv("search"))?;
        self.ilqr.validate().map_err(inv("ilqr"))?;
        self.dynamics.validate().map_err(inv("dynamics"))?;
        validate_policy(&self.policy).map_err(inv("policy"))?;
        self.pipeline.validate().map_err(inv("pipeline"))?;
        self.mdgps.validate().map_err(inv("mdgps"))?;
        self.model.validate().map_err(inv("model"))?;
        self.run.validate(conditions).map_err(inv("run"))
    }
}

/// A pendulum experiment (`environment = "pendulum"`).
pub type PendulumConfig = Experiment<PendulumParams, PendulumCostParams>;

/// A peg-insertion experiment (`environment = "peg"`).
pub type PegConfig = Experiment<PegParams, PegCostParams>;

/// A section every experiment variant has, by field name.
macro_rules! common_section {
    ($config:expr, $field:ident) => {
        match $config {
            Config::Pendulum(c) => &c.$field,
            Config::Peg(c) => &c.$field,
        }
    };
}

/// Sampler processes a run can have (`pipeline.samplers`, and every channel's room for them).
pub const MAX_SAMPLERS: usize = 12;

/// The longest run name.
pub const MAX_RUN_NAME: usize = 64;

/// The rule for a run name (`run.name`, `--run`, the scope of every service name
/// `smtgps/<run>/<channel>`): 1–64 characters of `A-Z a-z 0-9 . _ -`, not `.` or `..`. A `/`
/// is refused so that two runs can never share a service name. Err gives the reason.
pub fn check_run_name(name: &str) -> Result<(), &'static str> {
    if name.is_empty() {
        return Err("it is empty");
    }
    if name.len() > MAX_RUN_NAME {
        return Err("it is longer than 64 characters");
    }
    if name == "." || name == ".." {
        return Err("it is a path component");
    }
    if !name
        .bytes()
        .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'-'))
    {
        return Err("it has a character other than A-Z a-z 0-9 . _ -");
    }
    Ok(())
}

/// A loaded, validated experiment configuration.
// Loaded once per process; boxing the larger variant would buy nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq)]
pub enum Config {
    /// The pendulum swing-up.
    Pendulum(PendulumConfig),
    /// Peg insertion with the 7-DOF arm.
    Peg(PegConfig),
}

impl Config {
    /// Reads, parses and validates a config file.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, ConfigError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            file: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Parses and validates config text; `file` is used in error messages.
    pub fn parse(text: &str, file: &Path) -> Result<Self, ConfigError> {
        Self::parse_with(text, file, &[])
    }

    /// Parses and validates config text with `--set` overrides applied; `file` is used in
    /// error messages. A key left out takes its default; `run.task_order` left out is every
    /// condition in order.
    pub fn parse_with(
        text: &str,
        file: &Path,
        overrides: &[Override],
    ) -> Result<Self, ConfigError> {
        let text = &apply_overrides(text, overrides, file)?;
        let parse_err = |e: toml::de::Error| ConfigError::Parse {
            file: file.to_path_buf(),
            message: resolve::with_suggestion(e.to_string().trim_end().to_string(), text),
        };
        let table: toml::Table = toml::from_str(text).map_err(parse_err)?;
        let kind = table
            .get("environment")
            .and_then(|v| v.as_str())
            .map(str::to_string);
        let mut config = match kind.as_deref() {
            Some("pendulum") => Config::Pendulum(toml::from_str(text).map_err(parse_err)?),
            Some("peg") => Config::Peg(toml::from_str(text).map_err(parse_err)?),
            _ => {
                return Err(ConfigError::UnknownEnvironment {
                    file: file.to_path_buf(),
                    found: kind,
                });
            }
        };
        let has_order = table
            .get("run")
            .and_then(|r| r.as_table())
            .is_some_and(|r| r.contains_key("task_order"));
        if !has_order {
            let every: Vec<usize> = (0..config.conditions().len()).collect();
            match &mut config {
                Config::Pendulum(c) => c.run.task_order = every,
                Config::Peg(c) => c.run.task_order = every,
            }
        }
        config.validate(file)?;
        Ok(config)
    }

    /// Reads a config file with `--set`-style overrides (`["policy.mode=mdgps", …]`) applied;
    /// the error says which override or key is wrong.
    pub fn load_with_sets(path: impl AsRef<Path>, sets: &[&str]) -> Result<Self, String> {
        let overrides = sets
            .iter()
            .map(|s| Override::parse(s))
            .collect::<Result<Vec<_>, _>>()?;
        Self::load_resolved(path, &overrides)
            .map(|(c, _)| c)
            .map_err(|e| e.to_string())
    }

    /// Reads a config file, applies the overrides and validates it; returns the config and its
    /// resolved text (every key, its value and where it came from: what a run directory's
    /// `config.toml` holds).
    pub fn load_resolved(
        path: impl AsRef<Path>,
        overrides: &[Override],
    ) -> Result<(Self, String), ConfigError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            file: path.to_path_buf(),
            source,
        })?;
        let config = Self::parse_with(&text, path, overrides)?;
        let resolved = config.resolved_toml(&text, overrides, &path.display().to_string());
        Ok((config, resolved))
    }

    fn validate(&self, file: &Path) -> Result<(), ConfigError> {
        let inv = |section: &'static str| move |e| ConfigError::invalid(file, section, e);
        match self {
            Config::Pendulum(c) => {
                c.env.validate().map_err(inv("env"))?;
                c.cost.validate().map_err(inv("cost"))?;
                c.validate_common(file, 1, c.env.conditions.len())
            }
            Config::Peg(c) => {
                c.env.validate().map_err(inv("env"))?;
                c.cost.validate().map_err(inv("cost"))?;
                c.validate_common(file, smtgps_sim::peg::NUM_JOINTS, c.env.conditions.len())
            }
        }
    }

    /// `[run]`.
    pub fn run(&self) -> &RunConfig {
        common_section!(self, run)
    }

    /// `[controller]`.
    pub fn controller(&self) -> &ControllerConfig {
        common_section!(self, controller)
    }

    /// `[search]`.
    pub fn search(&self) -> &SearchConfig {
        common_section!(self, search)
    }

    /// `[ilqr]`.
    pub fn ilqr(&self) -> &IlqrConfig {
        common_section!(self, ilqr)
    }

    /// `[dynamics]`.
    pub fn dynamics(&self) -> &DynamicsConfig {
        common_section!(self, dynamics)
    }

    /// `[policy]`.
    pub fn policy(&self) -> &PolicyConfig {
        common_section!(self, policy)
    }

    /// `[pipeline]`.
    pub fn pipeline(&self) -> &PipelineConfig {
        common_section!(self, pipeline)
    }

    /// `[mdgps]`.
    pub fn mdgps(&self) -> &MdgpsConfig {
        common_section!(self, mdgps)
    }

    /// `[model]`.
    pub fn model(&self) -> &crate::local::teacher::ModelConfig {
        common_section!(self, model)
    }

    /// Algorithm 1's options: `[mdgps]`, its iterations defaulting to `[ilqr] max_iterations`.
    pub fn mdgps_options(&self) -> MdgpsOptions {
        self.mdgps().options(self.ilqr().max_iterations)
    }

    /// The actuator limits per action dimension (±max_torque, ±torque_limit): the policy's
    /// imitation targets are clipped to them.
    pub fn action_limits(&self) -> Vec<f64> {
        match self {
            Config::Pendulum(c) => vec![c.env.max_torque],
            Config::Peg(c) => c.env.torque_limit.to_vec(),
        }
    }

    /// The environment's name as written in the file.
    pub fn environment(&self) -> &'static str {
        match self {
            Config::Pendulum(_) => "pendulum",
            Config::Peg(_) => "peg",
        }
    }

    /// The task conditions as environment condition vectors, in `env.conditions` order.
    pub fn conditions(&self) -> Vec<Vec<f64>> {
        match self {
            Config::Pendulum(c) => c.env.condition_vectors(),
            Config::Peg(c) => c.env.conditions.iter().map(|c| c.to_vec()).collect(),
        }
    }

    /// A condition written in `env.conditions`' units (the pendulum's θ0 in units of π) as the
    /// environment takes it.
    pub fn condition_vector(&self, c: [f64; 2]) -> Vec<f64> {
        match self {
            Config::Pendulum(_) => smtgps_sim::pendulum::PendulumParams::condition_vector(c),
            Config::Peg(_) => c.to_vec(),
        }
    }
}

#[cfg(test)]
mod seed_tests {
    use super::*;

    #[test]
    fn the_run_seed_is_overridden_and_nothing_else() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/pendulum.toml");
        let text = std::fs::read_to_string(&path).unwrap();
        let old = Config::parse(&text, &path).unwrap();
        let set = [Override::parse("run.seed=7").unwrap()];
        let c = Config::parse_with(&text, &path, &Override::with_seed(&set, Some(42)).unwrap())
            .unwrap();
        assert_eq!(c.run().seed, 42, "--seed wins over a --set of run.seed");
        let mut back = c.clone();
        if let Config::Pendulum(p) = &mut back {
            p.run.seed = old.run().seed;
        }
        assert_eq!(back, old);
        assert!(Override::with_seed(&[], Some(u64::MAX)).is_err());
        // The file without a [run] section: the override makes one.
        let c = Config::parse_with(
            "environment = \"peg\"\n",
            &path,
            &Override::with_seed(&[], Some(5)).unwrap(),
        )
        .unwrap();
        assert_eq!(c.run().seed, 5);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::Mode;

    /// The pendulum experiment with every key written out (what configs/pendulum.toml resolves
    /// to; shared/tests/config_defaults.rs holds the two equal).
    const PENDULUM: &str = include_str!("../../tests/fixtures/pendulum-full.toml");

    fn parse(text: &str) -> Result<Config, ConfigError> {
        Config::parse(text, Path::new("configs/test.toml"))
    }

    /// The error of the shipped pendulum config with `from` replaced by `to`, checked to be
    /// [`ConfigError::Invalid`] naming `key`.
    fn invalid_key(from: &str, to: &str, key: &str) -> ConfigError {
        let text = PENDULUM.replace(from, to);
        assert_ne!(text, PENDULUM, "{from} not found in the shipped config");
        let e = parse(&text).unwrap_err();
        assert!(
            matches!(&e, ConfigError::Invalid { key: k, .. } if k == key),
            "{from} -> {e}"
        );
        e
    }

    #[test]
    fn shipped_pendulum_config_holds_the_defaults() {
        let Config::Pendulum(c) = parse(PENDULUM).expect("shipped config parses") else {
            panic!("not a pendulum config");
        };
        assert_eq!(c.env, PendulumParams::default());
        // Eq. 18 with a hold window: the state terms × 20 over the last 40 states, and the
        // precision term √(α + θ²) there.
        assert_eq!(
            c.cost,
            PendulumCostParams {
                final_multiplier: 20.0,
                hold_window: 40,
                hold_l1: 1.0,
                ..PendulumCostParams::default()
            }
        );
        assert_eq!(c.run.task_order, vec![0, 1, 2, 3]);
        // The learner's defaults, with the pendulum's own input features, scales and λ.
        assert_eq!(
            c.policy,
            PolicyConfig {
                features: crate::policy::Features::AngleTrig,
                input_scale: vec![1.0, 1.0, 0.125],
                ewc_lambda: 0.1,
                relabel_rounds: 5,
                lr_final_fraction: 0.1,
                ..PolicyConfig::default()
            }
        );
        assert_eq!(c.pipeline.samplers, 2);
    }

    #[test]
    fn policy_and_pipeline_keys_take_their_defaults_and_are_checked() {
        let text: String = PENDULUM
            .lines()
            .filter(|l| !l.starts_with("steps_per_task") && !l.starts_with("threads"))
            .map(|l| format!("{l}\n"))
            .collect();
        let c = parse(&text).unwrap();
        assert_eq!(
            c.policy().steps_per_task,
            PolicyConfig::default().steps_per_task
        );
        assert_eq!(c.pipeline().threads, 1);
        let text = PENDULUM.replace("mode = \"smtgps\"", "mode = \"policy1\"");
        let c = parse(&text).unwrap();
        assert_eq!(c.policy().mode, Mode::Policy1);
        for (from, to, key) in [
            ("samplers = 2", "samplers = 0", "pipeline.samplers"),
            ("samplers = 2", "samplers = 13", "pipeline.samplers"),
            ("threads = 2 ", "threads = 0 ", "pipeline.threads"),
            (
                "samplers = 2",
                "samplers = 2\ncollect_noise = -1.0",
                "pipeline.collect_noise",
            ),
            (
                "samplers = 2",
                "samplers = 2\ncollect_noise = nan",
                "pipeline.collect_noise",
            ),
            (
                "heartbeat_ms = 100",
                "heartbeat_ms = 0",
                "pipeline.heartbeat_ms",
            ),
            (
                "heartbeat_timeout_ms = 5000",
                "heartbeat_timeout_ms = 150",
                "pipeline.heartbeat_timeout_ms",
            ),
            (
                "samplers = 2",
                "samplers = 2\ntube_scale = -1.0",
                "pipeline.tube_scale",
            ),
            (
                "lr = 1e-3",
                "lr = 1e-3\ngpm_threshold = 1.5",
                "policy.gpm_threshold",
            ),
            (
                "lr = 1e-3",
                "lr = 1e-3\ngpm_from_layer = 3",
                "policy.gpm_from_layer",
            ),
            ("lr = 1e-3", "lr = 0.0", "policy.lr"),
            ("batch_size = 25", "batch_size = 0", "policy.batch_size"),
            (
                "steps_per_task = 4000",
                "steps_per_task = 0",
                "policy.steps_per_task",
            ),
        ] {
            invalid_key(from, to, key);
        }
        let text = PENDULUM.replace("mode = \"smtgps\"", "mode = \"mdgps\"");
        assert_eq!(parse(&text).unwrap().policy().mode, Mode::Mdgps);
        let e = parse(&PENDULUM.replace("mode = \"smtgps\"", "mode = \"batch\""))
            .unwrap_err()
            .to_string();
        assert!(e.contains("batch") && e.contains("mdgps"), "{e}");
        // In words: the value and the rule, no empty value and no debug text.
        let e = parse(&PENDULUM.replace("lr = 1e-3", "lr = -0.001"))
            .unwrap_err()
            .to_string();
        assert!(
            e.ends_with("policy.lr = -0.001: expected finite and > 0"),
            "{e}"
        );
    }

    #[test]
    fn the_mdgps_section_may_be_left_out_and_is_checked() {
        // Left out: the defaults, its iterations those of [ilqr].
        let without = PENDULUM.split("\n[mdgps]").next().unwrap_or(PENDULUM);
        assert!(!without.contains("policy_steps"));
        let c = parse(without).unwrap();
        let o = c.mdgps_options();
        assert_eq!(o.iterations, c.ilqr().max_iterations);
        assert_eq!(
            (o.policy_steps, o.min_step_mult, o.max_step_mult),
            (2000, 0.5, 3.0)
        );
        let with = |section: &str| format!("{without}\n[mdgps]\n{section}\n");
        let c = parse(&with("iterations = 7\npolicy_steps = 300")).unwrap();
        assert_eq!(c.mdgps_options().iterations, 7);
        assert_eq!(c.mdgps_options().policy_steps, 300);
        for (section, key) in [
            ("iterations = 0", "mdgps.iterations"),
            ("policy_steps = 0", "mdgps.policy_steps"),
            ("min_step_mult = 0.0", "mdgps.min_step_mult"),
            (
                "min_step_mult = 2.0\nmax_step_mult = 1.0",
                "mdgps.max_step_mult",
            ),
        ] {
            let e = parse(&with(section)).unwrap_err();
            assert!(
                matches!(&e, ConfigError::Invalid { key: k, .. } if k == key),
                "{section} -> {e}"
            );
        }
        let e = parse(&with("step = 1")).unwrap_err().to_string();
        assert!(e.contains("step"), "{e}");
    }

    #[test]
    fn shipped_peg_config_holds_the_defaults() {
        let text = include_str!("../../tests/fixtures/peg-full.toml");
        let Config::Peg(c) = parse(text).expect("shipped config parses") else {
            panic!("not a peg config");
        };
        assert_eq!(c.env, PegParams::default());
        assert_eq!(c.cost, PegCostParams::default());
        assert_eq!(c.policy.mode, Mode::Smtgps);
        let e = parse(&text.replace("peg_radius = 0.028", "peg_radius = 0.04")).unwrap_err();
        assert!(e.to_string().contains("env.peg_radius"), "{e}");
        let e = parse(&text.replace("gains = [0.32", "gains = [-0.32")).unwrap_err();
        assert!(e.to_string().contains("controller.gains[0]"), "{e}");
    }

    #[test]
    fn unknown_key_is_named_with_the_file() {
        let text = PENDULUM.replace("max_speed = 8.0", "max_speed = 8.0\nmax_sped = 3.0");
        let e = parse(&text).unwrap_err().to_string();
        assert!(
            e.contains("max_sped") && e.contains("configs/test.toml"),
            "{e}"
        );
        let text = PENDULUM.replace("[controller]", "[controller]\ngain = 1.0");
        let e = parse(&text).unwrap_err().to_string();
        assert!(e.contains("gain") && e.contains("configs/test.toml"), "{e}");
        let text = PENDULUM.replace("kind = \"zero\"", "kind = \"zeros\"");
        let e = parse(&text).unwrap_err().to_string();
        assert!(e.contains("zeros"), "{e}");
        let text = format!("{PENDULUM}\n[extra]\nx = 1\n");
        let e = parse(&text).unwrap_err().to_string();
        assert!(e.contains("extra"), "{e}");
    }

    /// `[model]` may be left out (its defaults), and when written its keys and ranges are
    /// checked like every other section's.
    #[test]
    fn the_model_section_is_optional_and_checked() {
        let c = parse(PENDULUM).unwrap();
        let text = format!(
            "{PENDULUM}\n[model]\nobservation = \"angle-trig\"\ninput_scale = [1.0, 1.0, 0.125]\n"
        );
        let with = parse(&text).unwrap();
        assert_eq!(c.model(), &crate::local::teacher::ModelConfig::default());
        assert_eq!(with.model().observation, crate::policy::Features::AngleTrig);
        assert_eq!(with.model().features, 200, "the rest keep their defaults");
        let e = parse(&format!("{PENDULUM}\n[model]\nfeatures_count = 3\n")).unwrap_err();
        assert!(e.to_string().contains("features_count"), "{e}");
        for (line, key) in [
            ("plan_limit = 1.5", "model.plan_limit"),
            ("plan_limit_share = -0.1", "model.plan_limit_share"),
            ("cem_elites = 400", "model.cem_elites"),
            ("ridge = 0.0", "model.ridge"),
            ("cem_rounds = 0", "model.cem_rounds"),
            ("cem_smoothing = -1.0", "model.cem_smoothing"),
            ("input_scale = [1.0, -1.0]", "model.input_scale"),
        ] {
            let e = parse(&format!("{PENDULUM}\n[model]\n{line}\n")).unwrap_err();
            assert!(
                matches!(&e, ConfigError::Invalid { key: k, .. } if k == key),
                "{line} -> {e}"
            );
        }
    }

    #[test]
    fn a_key_or_section_left_out_takes_its_default() {
        let text = PENDULUM.replace("w_v = 0.1\n", "");
        assert_ne!(text, PENDULUM);
        let c = parse(&text).unwrap();
        let Config::Pendulum(c) = c else {
            panic!("not a pendulum config")
        };
        assert_eq!(c.cost.w_v, PendulumCostParams::default().w_v);
        let without_dynamics: String = PENDULUM
            .split("\n[dynamics]")
            .next()
            .map(|head| {
                let tail = PENDULUM.split("\n[policy]").nth(1).unwrap_or("");
                format!("{head}\n[policy]{tail}")
            })
            .unwrap_or_default();
        assert!(!without_dynamics.contains("max_clusters"));
        assert_eq!(
            parse(&without_dynamics).unwrap().dynamics(),
            &DynamicsConfig::default()
        );
    }

    #[test]
    fn out_of_range_values_are_named() {
        for (from, to, key) in [
            ("dt = 0.05", "dt = -0.05", "env.dt"),
            ("w_u = 1e-3", "w_u = 0.0", "cost.w_u"),
            ("init_var = 1.0", "init_var = -1.0", "controller.init_var"),
            ("samples = 10", "samples = 1", "ilqr.samples"),
            ("kl_step = 1.0", "kl_step = 0.0", "ilqr.kl_step"),
            (
                "max_samples = 20",
                "max_samples = 1",
                "dynamics.max_samples",
            ),
            (
                "task_order = [0, 1, 2, 3]",
                "task_order = [0, 7]",
                "run.task_order[1]",
            ),
            ("name = \"default\"", "name = \"a/b\"", "run.name"),
            (
                "success_angle_over_pi = 0.1",
                "success_angle_over_pi = 1.5",
                "env.success_angle_over_pi",
            ),
        ] {
            let e = invalid_key(from, to, key);
            assert!(e.to_string().contains("configs/test.toml"), "{e}");
        }
    }

    #[test]
    fn wrong_type_and_unknown_environment() {
        let text = PENDULUM.replace("horizon = 100", "horizon = \"long\"");
        let e = parse(&text).unwrap_err().to_string();
        assert!(e.contains("horizon"), "{e}");
        let text = PENDULUM.replace("environment = \"pendulum\"", "environment = \"cartpole\"");
        let e = parse(&text).unwrap_err().to_string();
        assert!(
            e.contains("environment = \"cartpole\" is not known") && !e.contains("Some("),
            "{e}"
        );
        let text = PENDULUM.replace("environment = \"pendulum\"\n", "");
        let e = parse(&text).unwrap_err().to_string();
        assert!(e.contains("`environment` is missing"), "{e}");
        let e = Config::load("/nonexistent/x.toml").unwrap_err().to_string();
        assert!(e.contains("/nonexistent/x.toml"), "{e}");
    }
}
