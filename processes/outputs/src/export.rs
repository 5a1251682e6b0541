//! `smtgps export RUN [--task N] -o FILE`: the global policy π_θ of a run's checkpoint
//! (`learner-after-taskN.bin`) as a [safetensors](https://huggingface.co/docs/safetensors) file
//! that Python (numpy alone, or the `safetensors` package) and gymnasium can run.
//!
//! # Format (`format` = "smtgps-policy", `format_version` = "1")
//! Every tensor is F64 (little-endian, row-major), so the exported numbers are the learner's bit
//! for bit:
//!
//! | tensor              | shape                  | what                                          |
//! |---------------------|------------------------|-----------------------------------------------|
//! | `layers.{l}.weight` | (sizes[l+1], sizes[l]) | W_l, out × in (θ's order, `policy::mlp`)      |
//! | `layers.{l}.bias`   | (sizes[l+1])           | b_l                                           |
//! | `input.scale`       | (sizes[0])             | the observation normalisation's scale         |
//! | `input.bias`        | (sizes[0])             | … and its bias                                |
//! | `policy.variance`   | (dU)                   | diag Σ of π_θ(u\|o) = N(μθ(o), Σ)             |
//! | `action.limit`      | (dU)                   | the actuator limits: the environment clips u  |
//!
//! The mean action of a state x (dX entries) is
//! u = μθ(x) = W_{L−1} a_{L−1} + b_{L−1}, with a_0 = φ(x) ⊙ scale + bias and
//! a_{l+1} = σ(W_l a_l + b_l) for the hidden layers l < L − 1. φ is `architecture.features`:
//! "state" is φ(x) = x, "angle-trig" is φ(x) = [cos x0, sin x0, x1, …] (the pendulum's
//! [cos θ, sin θ, θ̇], gymnasium's Pendulum-v1 observation). σ is `architecture.activation`:
//! "relu" max(z, 0), "leaky-relu" z for z > 0 else 0.01 z, "softplus" ln(1 + eᶻ) (z itself past
//! z = 36), "tanh" tanh z. The environment applies clip(u, −limit, limit).
//!
//! `__metadata__` (string → string): `format`, `format_version`, `architecture` (JSON
//! {sizes, activation, features, d_state}), `environment`, `task` (N, 1-based), `checkpoint`
//! (the file name), `run_seed`, `horizon` (T, states per rollout: T − 1 steps), `dt`,
//! `conditions` (JSON: the environment's condition vectors in `env.conditions` order; the
//! pendulum's [θ0 rad, θ̇0 rad/s]), `task_order` (JSON: indices into `conditions`),
//! `environment_params` (the pendulum only, JSON: gravity, mass, length, dt, max_torque,
//! max_speed), and `smtgps_commit` (the build's commit). The header's keys are sorted, so one
//! checkpoint exports to the same bytes every time.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, TensorView};
use serde_json::json;
use smtgps_shared::config::{Config, ConfigError};
use smtgps_shared::method::experiment::make_env;
use smtgps_shared::policy::{GlobalPolicy, PolicyError, PolicyLearner};
use thiserror::Error;

/// The `format` metadata value.
pub const FORMAT: &str = "smtgps-policy";
/// The `format_version` metadata value this build writes.
pub const FORMAT_VERSION: &str = "1";

/// What stops an export, naming the file and the fix.
#[derive(Debug, Error)]
pub enum ExportError {
    /// The run directory is not there.
    #[error(
        "{dir} is not a run directory (it does not exist): give the directory `smtgps run` \
         wrote, runs/<run name> or its --out"
    )]
    NoRunDir {
        /// The directory given.
        dir: PathBuf,
    },
    /// The run directory could not be listed.
    #[error("{dir}: cannot list the run directory: {source}")]
    ListDir {
        /// The directory.
        dir: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// No checkpoint in the run directory.
    #[error(
        "{dir} holds no learner-after-taskN.bin: the run has not finished training a task yet; \
         wait for its first task (`smtgps status`) or continue it with `smtgps run <config> \
         --resume --out {dir}`"
    )]
    NoCheckpoint {
        /// The directory.
        dir: PathBuf,
    },
    /// `--task 0`.
    #[error(
        "--task 0: tasks count from 1 (learner-after-task1.bin is the policy after the first task)"
    )]
    TaskZero,
    /// The checkpoint of the task asked for is not there.
    #[error(
        "{file} does not exist: {dir} has the checkpoints of task(s) {}; choose one of them with \
         --task (or leave --task out for the last)",
        .present.iter().map(usize::to_string).collect::<Vec<_>>().join(", ")
    )]
    TaskAbsent {
        /// The missing file.
        file: PathBuf,
        /// The run directory.
        dir: PathBuf,
        /// The tasks whose checkpoints are there.
        present: Vec<usize>,
    },
    /// The run's `config.toml` could not be loaded.
    #[error("{0} (every run directory holds the config it ran with: is this a run directory?)")]
    Config(#[source] ConfigError),
    /// The environment of the config could not be built.
    #[error("{file}: the environment of the config: {message}")]
    Environment {
        /// The config file.
        file: PathBuf,
        /// Why.
        message: String,
    },
    /// The checkpoint could not be read or parsed.
    #[error(
        "{file}: {source}; it is not a policy checkpoint this build reads (a file cut short or \
         from another version): export another task with --task, or redo the task with \
         `smtgps run <config> --resume`"
    )]
    Checkpoint {
        /// The checkpoint.
        file: PathBuf,
        /// Why.
        source: PolicyError,
    },
    /// The checkpoint's policy does not fit the run's environment.
    #[error(
        "{file}: its policy acts on {what} {got}, the environment of {config} on {expected}: \
         the config.toml beside it is not the one it was trained with; export from the run's \
         own directory"
    )]
    Mismatch {
        /// The checkpoint.
        file: PathBuf,
        /// The config.
        config: PathBuf,
        /// Which dimension.
        what: &'static str,
        /// The environment's.
        expected: usize,
        /// The policy's.
        got: usize,
    },
    /// The safetensors library refused the tensors (a bug: the shapes are checked before).
    #[error("safetensors: {0}")]
    Safetensors(#[from] safetensors::SafeTensorError),
    /// The output file could not be written.
    #[error("{file}: cannot write the exported policy: {source} (does its directory exist?)")]
    Write {
        /// The output file.
        file: PathBuf,
        /// Why.
        source: std::io::Error,
    },
}

/// The checkpoint file of task `n` (1-based) in `dir`.
pub fn checkpoint_path(dir: &Path, n: usize) -> PathBuf {
    dir.join(format!("learner-after-task{n}.bin"))
}

/// The tasks K with a `learner-after-taskK.bin` in `dir`, ascending.
pub fn checkpoints(dir: &Path) -> Result<Vec<usize>, ExportError> {
    let entries = std::fs::read_dir(dir).map_err(|source| ExportError::ListDir {
        dir: dir.to_path_buf(),
        source,
    })?;
    let mut tasks: Vec<usize> = entries
        .filter_map(Result::ok)
        .filter_map(|e| {
            let name = e.file_name();
            let k = name
                .to_str()?
                .strip_prefix("learner-after-task")?
                .strip_suffix(".bin")?
                .parse::<usize>()
                .ok()?;
            (k >= 1 && e.path().is_file()).then_some(k)
        })
        .collect();
    tasks.sort_unstable();
    Ok(tasks)
}

/// What [`export`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct Exported {
    /// The task N (1-based) whose checkpoint was exported.
    pub task: usize,
    /// The checkpoint read.
    pub checkpoint: PathBuf,
    /// The file written.
    pub output: PathBuf,
    /// Its size in bytes.
    pub bytes: usize,
    /// The network's layer sizes.
    pub sizes: Vec<usize>,
    /// `architecture.activation` and `.features`, as written.
    pub activation: String,
    /// See `activation`.
    pub features: String,
}

impl Exported {
    /// The line `smtgps export` prints.
    pub fn line(&self) -> String {
        format!(
            "smtgps: exported the policy after task {} ({}: layers {:?}, {}, {} features) to {} \
             ({} bytes, F64 safetensors)",
            self.task,
            self.checkpoint.display(),
            self.sizes,
            self.activation,
            self.features,
            self.output.display(),
            self.bytes
        )
    }
}

/// Exports the policy of `run_dir`'s checkpoint of task `task` (1-based; None: the last one
/// there) to `output` (written durably, replacing a file there).
pub fn export(run_dir: &Path, task: Option<usize>, output: &Path) -> Result<Exported, ExportError> {
    if !run_dir.is_dir() {
        return Err(ExportError::NoRunDir {
            dir: run_dir.to_path_buf(),
        });
    }
    let present = checkpoints(run_dir)?;
    let task = match task {
        Some(0) => return Err(ExportError::TaskZero),
        Some(n) if present.contains(&n) => n,
        Some(n) => {
            if present.is_empty() {
                return Err(ExportError::NoCheckpoint {
                    dir: run_dir.to_path_buf(),
                });
            }
            return Err(ExportError::TaskAbsent {
                file: checkpoint_path(run_dir, n),
                dir: run_dir.to_path_buf(),
                present,
            });
        }
        None => *present.last().ok_or_else(|| ExportError::NoCheckpoint {
            dir: run_dir.to_path_buf(),
        })?,
    };
    let config = Config::load(run_dir.join("config.toml")).map_err(ExportError::Config)?;
    let checkpoint = checkpoint_path(run_dir, task);
    let learner =
        PolicyLearner::load(&checkpoint, None).map_err(|source| ExportError::Checkpoint {
            file: checkpoint.clone(),
            source,
        })?;
    let bytes = to_bytes(
        &config,
        &run_dir.join("config.toml"),
        &learner,
        &checkpoint,
        task,
    )?;
    smtgps_shared::durable::write_durably(output, &bytes).map_err(|source| ExportError::Write {
        file: output.to_path_buf(),
        source,
    })?;
    let policy = learner.policy();
    Ok(Exported {
        task,
        checkpoint,
        output: output.to_path_buf(),
        bytes: bytes.len(),
        sizes: policy.layout().sizes().to_vec(),
        activation: kebab(&policy.layout().activation()),
        features: kebab(&policy.features()),
    })
}

/// A serde enum's name as the config writes it ("leaky-relu", "angle-trig").
fn kebab<T: serde::Serialize>(v: &T) -> String {
    match serde_json::to_value(v) {
        Ok(serde_json::Value::String(s)) => s,
        other => format!("{other:?}"),
    }
}

/// An F64 tensor's bytes (little-endian).
fn le_bytes(values: &[f64]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// The safetensors bytes of `learner`'s policy (the checkpoint `checkpoint` of task `task`,
/// 1-based) in the run of `config` (read from `config_file`): see the module documentation.
pub fn to_bytes(
    config: &Config,
    config_file: &Path,
    learner: &PolicyLearner,
    checkpoint: &Path,
    task: usize,
) -> Result<Vec<u8>, ExportError> {
    let env = make_env(config).map_err(|e| ExportError::Environment {
        file: config_file.to_path_buf(),
        message: e.to_string(),
    })?;
    let dims = env.dims();
    let policy = learner.policy();
    let limits = config.action_limits();
    let mismatch = |what, expected, got| ExportError::Mismatch {
        file: checkpoint.to_path_buf(),
        config: config_file.to_path_buf(),
        what,
        expected,
        got,
    };
    if policy.d_obs() != dims.dx {
        return Err(mismatch("states of dimension", dims.dx, policy.d_obs()));
    }
    if policy.du() != dims.du {
        return Err(mismatch("actions of dimension", dims.du, policy.du()));
    }
    if limits.len() != dims.du {
        return Err(mismatch("action limits", dims.du, limits.len()));
    }
    let tensors = tensor_data(&policy, &limits);
    let views = tensors
        .iter()
        .map(|(name, shape, data)| {
            Ok((
                name.clone(),
                TensorView::new(Dtype::F64, shape.clone(), data)?,
            ))
        })
        .collect::<Result<Vec<_>, safetensors::SafeTensorError>>()?;
    let metadata = metadata(config, &policy, checkpoint, task, dims.horizon, dims.dt);
    canonical(safetensors::serialize(views, Some(metadata))?)
}

/// `file` (safetensors bytes) with its header's keys sorted, so that one checkpoint always
/// exports to the same bytes (the crate writes the metadata in a hash map's order). The data
/// offsets count from the end of the header, so the tensors' bytes stay as they are.
fn canonical(file: Vec<u8>) -> Result<Vec<u8>, ExportError> {
    use safetensors::SafeTensorError::{InvalidHeaderDeserialization, InvalidHeaderLength};
    use std::collections::BTreeMap;
    let bad = || ExportError::Safetensors(InvalidHeaderLength);
    let json = |e| ExportError::Safetensors(InvalidHeaderDeserialization(e));
    let n = file
        .get(..8)
        .and_then(|b| <[u8; 8]>::try_from(b).ok())
        .map(u64::from_le_bytes)
        .and_then(|n| usize::try_from(n).ok())
        .ok_or_else(bad)?;
    let header = file.get(8..8 + n).ok_or_else(bad)?;
    let mut entries: BTreeMap<String, serde_json::Value> =
        serde_json::from_slice(header).map_err(json)?;
    if let Some(meta) = entries.get_mut("__metadata__") {
        let sorted: BTreeMap<String, serde_json::Value> =
            serde_json::from_value(meta.take()).map_err(json)?;
        *meta = json!(sorted);
    }
    let mut text = serde_json::to_string(&entries).map_err(json)?.into_bytes();
    text.resize(text.len().next_multiple_of(8), b' ');
    let mut out = Vec::with_capacity(8 + text.len() + file.len() - 8 - n);
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(&text);
    out.extend_from_slice(&file[8 + n..]);
    Ok(out)
}

/// Every tensor of the file: name, shape and F64 bytes.
fn tensor_data(policy: &GlobalPolicy, limits: &[f64]) -> Vec<(String, Vec<usize>, Vec<u8>)> {
    let layout = policy.layout();
    let sizes = layout.sizes();
    let theta = policy.theta();
    let mut tensors = Vec::new();
    for l in 0..layout.n_layers() {
        tensors.push((
            format!("layers.{l}.weight"),
            vec![sizes[l + 1], sizes[l]],
            le_bytes(&theta[layout.weight_range(l)]),
        ));
        tensors.push((
            format!("layers.{l}.bias"),
            vec![sizes[l + 1]],
            le_bytes(&theta[layout.bias_range(l)]),
        ));
    }
    let n = policy.normalization();
    for (name, values) in [
        ("input.scale", &n.scale[..]),
        ("input.bias", &n.bias[..]),
        ("policy.variance", policy.variance()),
        ("action.limit", limits),
    ] {
        tensors.push((name.to_string(), vec![values.len()], le_bytes(values)));
    }
    tensors
}

/// `__metadata__`: see the module documentation.
fn metadata(
    config: &Config,
    policy: &GlobalPolicy,
    checkpoint: &Path,
    task: usize,
    horizon: usize,
    dt: f64,
) -> HashMap<String, String> {
    let architecture = json!({
        "sizes": policy.layout().sizes(),
        "activation": policy.layout().activation(),
        "features": policy.features(),
        "d_state": policy.d_obs(),
    });
    let mut m: HashMap<String, String> = [
        ("format", FORMAT.to_string()),
        ("format_version", FORMAT_VERSION.to_string()),
        ("architecture", architecture.to_string()),
        ("environment", config.environment().to_string()),
        ("task", task.to_string()),
        ("run_seed", config.run().seed.to_string()),
        ("horizon", horizon.to_string()),
        ("dt", dt.to_string()),
        ("conditions", json!(config.conditions()).to_string()),
        ("task_order", json!(config.run().task_order).to_string()),
        ("smtgps_commit", smtgps_process::COMMIT.to_string()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    if let Some(name) = checkpoint.file_name().and_then(|n| n.to_str()) {
        m.insert("checkpoint".into(), name.to_string());
    }
    if let Config::Pendulum(c) = config {
        let p = &c.env;
        let params = json!({
            "gravity": p.gravity,
            "mass": p.mass,
            "length": p.length,
            "dt": p.dt,
            "max_torque": p.max_torque,
            "max_speed": p.max_speed,
        });
        m.insert("environment_params".into(), params.to_string());
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;
    use safetensors::SafeTensors;
    use smtgps_shared::policy::{Activation, Features, PolicyConfig};

    fn pendulum_config() -> (Config, PathBuf) {
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/pendulum.toml");
        (Config::load(&file).unwrap(), file)
    }

    fn learner(activation: Activation, features: Features) -> PolicyLearner {
        PolicyLearner::new(
            2,
            1,
            PolicyConfig {
                hidden: vec![5, 3],
                activation,
                features,
                init_std: 0.7,
                seed: 3,
                ..PolicyConfig::default()
            },
        )
        .unwrap()
    }

    fn f64s(t: &safetensors::tensor::TensorView<'_>) -> Vec<f64> {
        assert_eq!(t.dtype(), Dtype::F64);
        t.data()
            .chunks_exact(8)
            .map(|b| f64::from_le_bytes(b.try_into().unwrap()))
            .collect()
    }

    #[test]
    fn the_file_holds_theta_in_its_order_and_the_metadata() {
        let (config, file) = pendulum_config();
        let l = learner(Activation::LeakyRelu, Features::AngleTrig);
        // The file of task 2's checkpoint.
        let export = || {
            to_bytes(
                &config,
                &file,
                &l,
                Path::new("x/learner-after-task2.bin"),
                2,
            )
        };
        let bytes = export().unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let mut names = st.names();
        names.sort();
        assert_eq!(
            names,
            [
                "action.limit",
                "input.bias",
                "input.scale",
                "layers.0.bias",
                "layers.0.weight",
                "layers.1.bias",
                "layers.1.weight",
                "layers.2.bias",
                "layers.2.weight",
                "policy.variance",
            ]
        );
        // W_0 is 5 × 3 (angle-trig: three inputs), row-major as θ: W_0[i][j] = θ[3 i + j].
        let w0 = st.tensor("layers.0.weight").unwrap();
        assert_eq!(w0.shape(), [5, 3]);
        assert_eq!(f64s(&w0)[..], l.theta()[..15]);
        assert_eq!(
            f64s(&st.tensor("layers.0.bias").unwrap())[..],
            l.theta()[15..20]
        );
        let w2 = st.tensor("layers.2.weight").unwrap();
        assert_eq!(w2.shape(), [1, 3]);
        assert_eq!(f64s(&st.tensor("action.limit").unwrap()), [2.0]);
        assert_eq!(f64s(&st.tensor("policy.variance").unwrap()), [1.0]);
        let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
        let m = header.metadata().as_ref().unwrap();
        assert_eq!(m["format"], "smtgps-policy");
        assert_eq!(m["format_version"], "1");
        assert_eq!(m["task"], "2");
        assert_eq!(m["checkpoint"], "learner-after-task2.bin");
        assert_eq!(m["environment"], "pendulum");
        assert_eq!(m["horizon"], "100");
        assert_eq!(m["dt"], "0.05");
        assert_eq!(m["task_order"], "[0,1,2,3]");
        let arch: serde_json::Value = serde_json::from_str(&m["architecture"]).unwrap();
        assert_eq!(
            arch,
            json!({"sizes": [3, 5, 3, 1], "activation": "leaky-relu",
                   "features": "angle-trig", "d_state": 2})
        );
        let conditions: Vec<Vec<f64>> = serde_json::from_str(&m["conditions"]).unwrap();
        assert_eq!(conditions, config.conditions());
        assert_eq!(conditions[3], [std::f64::consts::PI, 0.0]);
        let params: serde_json::Value = serde_json::from_str(&m["environment_params"]).unwrap();
        assert_eq!(params["max_speed"], 8.0);
        assert_eq!(m["smtgps_commit"], smtgps_process::COMMIT);

        // The same bytes every time (the crate's metadata map has a random order), keys sorted.
        for _ in 0..4 {
            let again = export().unwrap();
            assert_eq!(again, bytes);
        }
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        assert_eq!(n % 8, 0);
        let header = std::str::from_utf8(&bytes[8..8 + n]).unwrap();
        let keys: Vec<usize> = ["__metadata__", "action.limit", "architecture", "checkpoint"]
            .iter()
            .map(|k| header.find(&format!("\"{k}\"")).unwrap())
            .collect();
        assert!(keys[0] < keys[1] && keys[2] < keys[3], "{header}");
    }

    #[test]
    fn a_policy_of_other_dimensions_is_refused_naming_both_files() {
        let (config, file) = pendulum_config();
        let wrong = PolicyLearner::new(3, 1, PolicyConfig::default()).unwrap();
        let e = to_bytes(
            &config,
            &file,
            &wrong,
            Path::new("r/learner-after-task1.bin"),
            1,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("r/learner-after-task1.bin"), "{e}");
        assert!(
            e.contains("pendulum.toml") && e.contains("states of dimension 3"),
            "{e}"
        );
    }

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("smtgps-export-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn the_errors_name_the_file_and_the_fix() {
        let dir = scratch("errors");
        let out = dir.join("p.safetensors");
        let missing = dir.join("nope");
        let e = export(&missing, None, &out).unwrap_err().to_string();
        assert!(e.contains("nope") && e.contains("smtgps run"), "{e}");
        let e = export(&dir, None, &out).unwrap_err().to_string();
        assert!(
            e.contains("no learner-after-taskN.bin") && e.contains("--resume"),
            "{e}"
        );
        assert!(matches!(
            export(&dir, Some(0), &out),
            Err(ExportError::TaskZero)
        ));

        let (_, file) = pendulum_config();
        std::fs::copy(&file, dir.join("config.toml")).unwrap();
        let l = learner(Activation::Relu, Features::AngleTrig);
        l.save(&checkpoint_path(&dir, 1)).unwrap();
        l.save(&checkpoint_path(&dir, 3)).unwrap();
        std::fs::write(dir.join("learner-after-taskx.bin"), b"").unwrap();
        assert_eq!(checkpoints(&dir).unwrap(), [1, 3]);
        let e = export(&dir, Some(2), &out).unwrap_err().to_string();
        assert!(
            e.contains("learner-after-task2.bin does not exist") && e.contains("task(s) 1, 3"),
            "{e}"
        );
        let done = export(&dir, None, &out).unwrap();
        assert_eq!(done.task, 3);
        assert_eq!(done.bytes as u64, std::fs::metadata(&out).unwrap().len());
        assert!(done.line().contains("after task 3"), "{}", done.line());

        std::fs::write(checkpoint_path(&dir, 3), b"SMTGPSPL\x05").unwrap();
        let e = export(&dir, None, &out).unwrap_err().to_string();
        assert!(
            e.contains("learner-after-task3.bin") && e.contains("--task"),
            "{e}"
        );
        let e = export(&dir, Some(1), &dir.join("no/such/dir.safetensors"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("no/such/dir.safetensors") && e.contains("directory"),
            "{e}"
        );
        std::fs::write(dir.join("config.toml"), "environment = \"cartpole\"\n").unwrap();
        let e = export(&dir, Some(1), &out).unwrap_err().to_string();
        assert!(
            e.contains("config.toml") && e.contains("environment"),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
