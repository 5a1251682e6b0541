//! Experiment configuration files (TOML).
//!
//! A file names its environment at the top (`environment = "pendulum"` or `"peg"`) and then
//! has the sections of that experiment: `[run]`, `[env]`, `[cost]`, `[controller]`. Every key
//! is required (the shipped files in `configs/` hold every default), an unknown key is an error,
//! and every value is range-checked; each error names the file and the key.

use serde::Deserialize;
use std::path::{Path, PathBuf};
use thiserror::Error;

use crate::cost::PendulumCostParams;
use crate::ilqr::{DynamicsConfig, IlqrConfig};
use smtgps_sim::params::{ParamError, non_negative, positive};
use smtgps_sim::peg::PegParams;
use smtgps_sim::pendulum::PendulumParams;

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
    #[error(
        "{file}: environment = {found:?} is not known; set the top-level key `environment` to \"pendulum\" or \"peg\""
    )]
    UnknownEnvironment {
        /// The file.
        file: PathBuf,
        /// What was there (None: missing).
        found: Option<String>,
    },
    /// A value is out of its allowed range.
    #[error("{file}: {key} = {value}: {expected}")]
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
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// The run's name: it scopes shared-memory services (`smtgps/<name>/<channel>`) and names
    /// the run directory.
    pub name: String,
    /// Seed of every random stream of the run.
    pub seed: u64,
    /// The order in which the task conditions arrive: indices into `env.conditions`.
    pub task_order: Vec<usize>,
}

impl RunConfig {
    fn validate(&self, conditions: usize) -> Result<(), ParamError> {
        let name_ok = !self.name.is_empty()
            && self
                .name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
        if !name_ok {
            return Err(ParamError::new(
                "name",
                &self.name,
                "must be non-empty and use only letters, digits, '-' and '_'",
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

/// `[controller]`: the initial local controller, by `kind`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum ControllerConfig {
    /// K = 0, k = 0, C = init_var · I.
    Zero {
        /// Variance of the controller's noise.
        init_var: f64,
    },
    /// [GPS] `init_lqr`: the LQR holding x0 under guessed dynamics q' = q + dt q̇ + dt² G u.
    GuessedDynamics {
        /// Variance scale of the controller.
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

/// The peg cost of eq. 19 (its weights are defined with the cost; re-exported here).
pub use crate::cost::PegCostParams;

/// A pendulum experiment (`environment = "pendulum"`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PendulumConfig {
    /// Always "pendulum".
    pub environment: String,
    /// `[run]`.
    pub run: RunConfig,
    /// `[env]`.
    pub env: PendulumParams,
    /// `[cost]`.
    pub cost: PendulumCostParams,
    /// `[controller]`.
    pub controller: ControllerConfig,
    /// `[ilqr]`.
    pub ilqr: IlqrConfig,
    /// `[dynamics]`.
    pub dynamics: DynamicsConfig,
}

/// A peg-insertion experiment (`environment = "peg"`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PegConfig {
    /// Always "peg".
    pub environment: String,
    /// `[run]`.
    pub run: RunConfig,
    /// `[env]`.
    pub env: PegParams,
    /// `[cost]`.
    pub cost: PegCostParams,
    /// `[controller]`.
    pub controller: ControllerConfig,
    /// `[ilqr]`.
    pub ilqr: IlqrConfig,
    /// `[dynamics]`.
    pub dynamics: DynamicsConfig,
}

/// A loaded, validated experiment configuration.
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
        let parse_err = |e: toml::de::Error| ConfigError::Parse {
            file: file.to_path_buf(),
            message: e.to_string().trim_end().to_string(),
        };
        let table: toml::Table = toml::from_str(text).map_err(parse_err)?;
        let kind = table
            .get("environment")
            .and_then(|v| v.as_str())
            .map(str::to_string);
        let config = match kind.as_deref() {
            Some("pendulum") => Config::Pendulum(toml::from_str(text).map_err(parse_err)?),
            Some("peg") => Config::Peg(toml::from_str(text).map_err(parse_err)?),
            _ => {
                return Err(ConfigError::UnknownEnvironment {
                    file: file.to_path_buf(),
                    found: kind,
                });
            }
        };
        config.validate(file)?;
        Ok(config)
    }

    fn validate(&self, file: &Path) -> Result<(), ConfigError> {
        let inv = |section: &'static str| move |e| ConfigError::invalid(file, section, e);
        match self {
            Config::Pendulum(c) => {
                c.env.validate().map_err(inv("env"))?;
                c.cost.validate().map_err(inv("cost"))?;
                c.controller.validate(1).map_err(inv("controller"))?;
                c.ilqr.validate().map_err(inv("ilqr"))?;
                c.dynamics.validate().map_err(inv("dynamics"))?;
                c.run.validate(c.env.conditions.len()).map_err(inv("run"))
            }
            Config::Peg(c) => {
                c.env.validate().map_err(inv("env"))?;
                c.cost.validate().map_err(inv("cost"))?;
                c.controller
                    .validate(smtgps_sim::peg::NUM_JOINTS)
                    .map_err(inv("controller"))?;
                c.ilqr.validate().map_err(inv("ilqr"))?;
                c.dynamics.validate().map_err(inv("dynamics"))?;
                c.run.validate(c.env.conditions.len()).map_err(inv("run"))
            }
        }
    }

    /// `[run]`.
    pub fn run(&self) -> &RunConfig {
        match self {
            Config::Pendulum(c) => &c.run,
            Config::Peg(c) => &c.run,
        }
    }

    /// `[controller]`.
    pub fn controller(&self) -> &ControllerConfig {
        match self {
            Config::Pendulum(c) => &c.controller,
            Config::Peg(c) => &c.controller,
        }
    }

    /// `[ilqr]`.
    pub fn ilqr(&self) -> &IlqrConfig {
        match self {
            Config::Pendulum(c) => &c.ilqr,
            Config::Peg(c) => &c.ilqr,
        }
    }

    /// `[dynamics]`.
    pub fn dynamics(&self) -> &DynamicsConfig {
        match self {
            Config::Pendulum(c) => &c.dynamics,
            Config::Peg(c) => &c.dynamics,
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
}

#[cfg(test)]
mod tests {
    use super::*;

    const PENDULUM: &str = include_str!("../../configs/pendulum.toml");

    fn parse(text: &str) -> Result<Config, ConfigError> {
        Config::parse(text, Path::new("configs/test.toml"))
    }

    #[test]
    fn shipped_pendulum_config_holds_the_defaults() {
        let Config::Pendulum(c) = parse(PENDULUM).expect("shipped config parses") else {
            panic!("not a pendulum config");
        };
        assert_eq!(c.env, PendulumParams::default());
        assert_eq!(c.cost, PendulumCostParams::default());
        assert_eq!(c.run.task_order, vec![0, 1, 2, 3]);
    }

    #[test]
    fn shipped_peg_config_holds_the_defaults() {
        let text = include_str!("../../configs/peg.toml");
        let Config::Peg(c) = parse(text).expect("shipped config parses") else {
            panic!("not a peg config");
        };
        assert_eq!(c.env, PegParams::default());
        assert_eq!(c.cost, PegCostParams::default());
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

    #[test]
    fn missing_key_is_named() {
        let text = PENDULUM.replace("w_v = 0.1\n", "");
        let e = parse(&text).unwrap_err().to_string();
        assert!(e.contains("w_v") && e.contains("configs/test.toml"), "{e}");
    }

    #[test]
    fn out_of_range_values_are_named() {
        for (from, to, key) in [
            ("dt = 0.05", "dt = -0.05", "env.dt"),
            ("w_u = 1e-3", "w_u = 0.0", "cost.w_u"),
            ("init_var = 1.0", "init_var = -1.0", "controller.init_var"),
            ("samples = 5", "samples = 1", "ilqr.samples"),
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
            let text = PENDULUM.replace(from, to);
            assert_ne!(text, PENDULUM, "{from} not found in the shipped config");
            let e = parse(&text).unwrap_err();
            assert!(
                matches!(&e, ConfigError::Invalid { key: k, .. } if k == key),
                "{from} -> {e}"
            );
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
        assert!(e.contains("cartpole") && e.contains("environment"), "{e}");
        let e = Config::load("/nonexistent/x.toml").unwrap_err().to_string();
        assert!(e.contains("/nonexistent/x.toml"), "{e}");
    }
}
