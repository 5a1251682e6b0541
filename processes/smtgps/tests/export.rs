//! `smtgps export`: the safetensors file holds the learner's policy bit for bit, a forward pass
//! written from the format alone (here in Rust, and in Python with numpy and the `safetensors`
//! package) gives `GlobalPolicy::mean_action`, and `scripts/gym_eval.py` in gymnasium's
//! Pendulum-v1 finds smtgps's own evaluation of the policy.
//!
//! Python: `SMTGPS_PYTHON` (a python executable), else `python3`. Without numpy and safetensors
//! (and gymnasium, for the gym test) the Python tests print why and pass, unless
//! `SMTGPS_REQUIRE_PYTHON=1` (CI), which makes that a failure.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use safetensors::SafeTensors;
use safetensors::tensor::Dtype;
use smtgps_shared::config::Config;
use smtgps_shared::local::trajectory::rollout_actor;
use smtgps_shared::method::experiment::{make_cost, make_env};
use smtgps_shared::policy::{
    Activation, Features, GlobalPolicy, Normalization, PolicyConfig, PolicyLearner, TaskData,
};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("smtgps-export-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn pendulum_config() -> Config {
    Config::load(repo().join("configs/pendulum.toml")).unwrap()
}

/// A run directory as `smtgps run` leaves it (config.toml, learner-after-taskK.bin) holding
/// `learners` (task 1, 2, …).
fn run_dir(name: &str, learners: &[PolicyLearner]) -> PathBuf {
    let dir = scratch(name);
    std::fs::copy(
        repo().join("configs/pendulum.toml"),
        dir.join("config.toml"),
    )
    .unwrap();
    for (k, l) in learners.iter().enumerate() {
        l.save(&dir.join(format!("learner-after-task{}.bin", k + 1)))
            .unwrap();
    }
    dir
}

/// Runs `smtgps export` and returns the file it wrote.
fn export(dir: &Path, task: Option<usize>) -> PathBuf {
    let out = dir.join("policy.safetensors");
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_smtgps"));
    cmd.arg("export").arg(dir).arg("-o").arg(&out);
    if let Some(n) = task {
        cmd.args(["--task", &n.to_string()]);
    }
    let o = cmd.output().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "smtgps export failed: {stdout}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        stdout.contains("exported the policy after task"),
        "{stdout}"
    );
    out
}

/// The pendulum's policy trained cheaply on a made-up controller (u* = −10 wrap θ − 2 θ̇,
/// clipped) over a grid of states, `tasks` times (each training adds an anchor, as a run does).
fn trained(tasks: usize) -> Vec<PolicyLearner> {
    let config = pendulum_config();
    let mut l = PolicyLearner::new(2, 1, config.policy().clone()).unwrap();
    let mut out = Vec::new();
    for task in 0..tasks {
        let (mut obs, mut targets) = (Vec::new(), Vec::new());
        for i in 0..24 {
            for j in 0..12 {
                let th = -3.0 + 6.0 * i as f64 / 23.0 + task as f64 * 0.1;
                let v = -6.0 + 12.0 * j as f64 / 11.0;
                let wrapped = (th + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                    - std::f64::consts::PI;
                obs.extend([th, v]);
                targets.push((-10.0 * wrapped - 2.0 * v).clamp(-2.5, 2.5));
            }
        }
        let n = targets.len();
        let data = TaskData::new(2, 1, obs, targets, vec![4.0; n]).unwrap();
        l.train_task_steps(&data, 600).unwrap();
        out.push(l.clone());
    }
    out
}

/// Untrained policies with every activation and both feature maps (weights N(0, 0.6²), a
/// normalisation that is not the identity), so the forward pass is checked on each.
fn variants() -> Vec<(String, PolicyLearner)> {
    let mut out = Vec::new();
    for activation in [
        Activation::Relu,
        Activation::LeakyRelu,
        Activation::Softplus,
        Activation::Tanh,
    ] {
        for features in [Features::State, Features::AngleTrig] {
            let mut l = PolicyLearner::new(
                2,
                1,
                PolicyConfig {
                    hidden: vec![7, 5],
                    activation,
                    features,
                    init_std: 0.6,
                    seed: 11,
                    ..PolicyConfig::default()
                },
            )
            .unwrap();
            let d = features.dim(2);
            l.set_normalization(Normalization {
                scale: (0..d).map(|i| 0.5 + 0.25 * i as f64).collect(),
                bias: (0..d).map(|i| 0.3 - 0.2 * i as f64).collect(),
            })
            .unwrap();
            out.push((format!("{activation:?}-{features:?}"), l));
        }
    }
    out
}

/// Fixed states: near upright, hanging, many turns, fast, and far out of the training range.
const STATES: [[f64; 2]; 9] = [
    [0.0, 0.0],
    [0.05, -0.3],
    [-0.4, 1.7],
    [std::f64::consts::PI, 0.0],
    [2.5, -6.0],
    [-7.9, 8.0],
    [13.0, -3.3],
    [-30.0, 40.0],
    [1e-3, 1e-3],
];

fn f64s(data: &[u8]) -> Vec<f64> {
    data.chunks_exact(8)
        .map(|b| f64::from_le_bytes(b.try_into().unwrap()))
        .collect()
}

/// An exported file as the format describes it: tensors by name (shape, values) and metadata.
struct Exported {
    tensors: HashMap<String, (Vec<usize>, Vec<f64>)>,
    metadata: HashMap<String, String>,
}

fn read(path: &Path) -> Exported {
    let bytes = std::fs::read(path).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let tensors = st
        .iter()
        .map(|(name, t)| {
            assert_eq!(t.dtype(), Dtype::F64, "{name}");
            (name.to_string(), (t.shape().to_vec(), f64s(t.data())))
        })
        .collect();
    let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
    Exported {
        tensors,
        metadata: header.metadata().clone().unwrap(),
    }
}

impl Exported {
    fn arch(&self) -> serde_json::Value {
        serde_json::from_str(&self.metadata["architecture"]).unwrap()
    }

    fn tensor(&self, name: &str) -> &(Vec<usize>, Vec<f64>) {
        self.tensors
            .get(name)
            .unwrap_or_else(|| panic!("no tensor {name}"))
    }

    /// The format's forward pass, from the file alone: u = MLP(φ(x) ⊙ scale + bias).
    fn mean_action(&self, x: &[f64]) -> Vec<f64> {
        let arch = self.arch();
        let sizes: Vec<usize> = serde_json::from_value(arch["sizes"].clone()).unwrap();
        let mut a: Vec<f64> = match arch["features"].as_str().unwrap() {
            "state" => x.to_vec(),
            "angle-trig" => [&[x[0].cos(), x[0].sin()], &x[1..]].concat(),
            other => panic!("features {other}"),
        };
        let (_, scale) = self.tensor("input.scale");
        let (_, bias) = self.tensor("input.bias");
        a = a
            .iter()
            .zip(scale)
            .zip(bias)
            .map(|((a, s), b)| a * s + b)
            .collect();
        let last = sizes.len() - 2;
        for l in 0..=last {
            let (shape, w) = self.tensor(&format!("layers.{l}.weight"));
            let (_, b) = self.tensor(&format!("layers.{l}.bias"));
            assert_eq!(shape, &[sizes[l + 1], sizes[l]]);
            a = (0..sizes[l + 1])
                .map(|i| {
                    let z = b[i]
                        + (0..sizes[l])
                            .map(|j| w[i * sizes[l] + j] * a[j])
                            .sum::<f64>();
                    if l == last {
                        return z;
                    }
                    match arch["activation"].as_str().unwrap() {
                        "relu" => z.max(0.0),
                        "leaky-relu" => {
                            if z > 0.0 {
                                z
                            } else {
                                0.01 * z
                            }
                        }
                        "softplus" => {
                            if z > 36.0 {
                                z
                            } else {
                                z.exp().ln_1p()
                            }
                        }
                        "tanh" => z.tanh(),
                        other => panic!("activation {other}"),
                    }
                })
                .collect();
        }
        a
    }
}

fn assert_same_policy(file: &Exported, policy: &GlobalPolicy, limits: &[f64]) {
    let layout = policy.layout();
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    let mut names = vec![
        "input.scale".to_string(),
        "input.bias".into(),
        "policy.variance".into(),
        "action.limit".into(),
    ];
    for l in 0..layout.n_layers() {
        let (shape, w) = file.tensor(&format!("layers.{l}.weight"));
        assert_eq!(shape, &[layout.sizes()[l + 1], layout.sizes()[l]]);
        assert_eq!(bits(w), bits(&policy.theta()[layout.weight_range(l)]));
        let (shape, b) = file.tensor(&format!("layers.{l}.bias"));
        assert_eq!(shape, &[layout.sizes()[l + 1]]);
        assert_eq!(bits(b), bits(&policy.theta()[layout.bias_range(l)]));
        names.extend([format!("layers.{l}.weight"), format!("layers.{l}.bias")]);
    }
    let n = policy.normalization();
    assert_eq!(bits(&file.tensor("input.scale").1), bits(&n.scale));
    assert_eq!(bits(&file.tensor("input.bias").1), bits(&n.bias));
    assert_eq!(
        bits(&file.tensor("policy.variance").1),
        bits(policy.variance())
    );
    assert_eq!(bits(&file.tensor("action.limit").1), bits(limits));
    let mut present: Vec<&String> = file.tensors.keys().collect();
    present.sort();
    names.sort();
    assert_eq!(
        present,
        names.iter().collect::<Vec<_>>(),
        "no other tensors"
    );
    let arch = file.arch();
    assert_eq!(arch["sizes"], serde_json::json!(layout.sizes()));
    assert_eq!(arch["d_state"], 2);
}

#[test]
fn the_export_holds_the_policy_bit_for_bit_and_its_forward_pass() {
    let config = pendulum_config();
    let learners = trained(2);
    let dir = run_dir("roundtrip", &learners);
    for (task, learner) in [(Some(1), &learners[0]), (None, &learners[1])] {
        let file = read(&export(&dir, task));
        let mut policy = learner.policy();
        assert_same_policy(&file, &policy, &config.action_limits());
        let m = &file.metadata;
        assert_eq!(m["task"], task.unwrap_or(2).to_string());
        assert_eq!(m["format"], "smtgps-policy");
        assert_eq!(m["format_version"], "1");
        assert_eq!(m["environment"], "pendulum");
        assert_eq!(m["run_seed"], config.run().seed.to_string());
        assert_eq!(m["horizon"], "100");
        assert_eq!(m["dt"].parse::<f64>().unwrap(), 0.05);
        let conditions: Vec<Vec<f64>> = serde_json::from_str(&m["conditions"]).unwrap();
        assert_eq!(conditions, config.conditions());
        let order: Vec<usize> = serde_json::from_str(&m["task_order"]).unwrap();
        assert_eq!(order, config.run().task_order);
        assert_eq!(file.arch()["features"], "angle-trig");
        assert_eq!(file.arch()["activation"], "relu");
        for x in STATES {
            let mut u = [0.0];
            policy.mean_action(&x, &mut u);
            let v = file.mean_action(&x);
            assert!((u[0] - v[0]).abs() <= 1e-12, "at {x:?}: {u:?} vs {v:?}");
        }
    }
    // The two tasks' policies differ, so picking the task matters.
    assert_ne!(learners[0].theta(), learners[1].theta());

    for (name, learner) in variants() {
        let dir = run_dir(&format!("variant-{name}"), std::slice::from_ref(&learner));
        let file = read(&export(&dir, None));
        let mut policy = learner.policy();
        assert_same_policy(&file, &policy, &config.action_limits());
        let mut spread = Vec::new();
        for x in STATES {
            let mut u = [0.0];
            policy.mean_action(&x, &mut u);
            let v = file.mean_action(&x);
            assert!(
                (u[0] - v[0]).abs() <= 1e-12,
                "{name} at {x:?}: {u:?} vs {v:?}"
            );
            spread.push(u[0]);
        }
        assert!(
            spread.iter().any(|u| (u - spread[0]).abs() > 1e-3),
            "{name}: the policy is constant over the states, the check would be vacuous"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_requests_are_refused_naming_the_file_and_the_fix() {
    let dir = run_dir("refused", &trained(1));
    let run = |args: &[&str]| {
        let o = Command::new(env!("CARGO_BIN_EXE_smtgps"))
            .arg("export")
            .args(args)
            .output()
            .unwrap();
        assert!(!o.status.success(), "{args:?} succeeded");
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let d = dir.to_str().unwrap();
    let out = dir.join("p.safetensors");
    let o = out.to_str().unwrap();
    let e = run(&[d, "--task", "3", "-o", o]);
    assert!(
        e.contains("learner-after-task3.bin does not exist") && e.contains("task(s) 1"),
        "{e}"
    );
    let e = run(&[&format!("{d}/missing"), "-o", o]);
    assert!(
        e.contains("missing") && e.contains("not a run directory"),
        "{e}"
    );
    assert!(!out.exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The Python to use, or why there is none (with what to install). `modules` must import.
fn python(modules: &str) -> Result<PathBuf, String> {
    let exe = std::env::var_os("SMTGPS_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("python3"));
    let fix = "install them (python3 -m venv target/ci-venv && target/ci-venv/bin/pip install \
               numpy safetensors gymnasium) and set SMTGPS_PYTHON=target/ci-venv/bin/python; \
               SMTGPS_REQUIRE_PYTHON=1 makes this a failure";
    match Command::new(&exe)
        .args(["-c", &format!("import {modules}")])
        .output()
    {
        Err(e) => Err(format!("no Python: {} ({e}); {fix}", exe.display())),
        Ok(o) if !o.status.success() => Err(format!(
            "{} cannot import {modules} ({}); {fix}",
            exe.display(),
            String::from_utf8_lossy(&o.stderr)
                .lines()
                .last()
                .unwrap_or("")
        )),
        Ok(_) => Ok(exe),
    }
}

/// [`python`], or None after printing the skip (a failure under `SMTGPS_REQUIRE_PYTHON=1`).
fn python_or_skip(test: &str, modules: &str) -> Option<PathBuf> {
    match python(modules) {
        Ok(p) => Some(p),
        Err(why) if std::env::var("SMTGPS_REQUIRE_PYTHON").as_deref() == Ok("1") => {
            panic!("{test}: SMTGPS_REQUIRE_PYTHON=1 but {why}")
        }
        Err(why) => {
            eprintln!("{test}: SKIPPED: {why}");
            None
        }
    }
}

fn run_python(python: &Path, args: &[&str], stdin: &str) -> String {
    use std::io::Write as _;
    let mut child = Command::new(python)
        .args(args)
        .current_dir(repo())
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(stdin.as_bytes())
        .unwrap();
    let o = child.wait_with_output().unwrap();
    assert!(
        o.status.success(),
        "{} {args:?} failed:\n{}",
        python.display(),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8(o.stdout).unwrap()
}

/// The forward pass in Python from the format's description, on the file as the `safetensors`
/// package reads it: the actions at the states of stdin (JSON), as JSON.
const PY_FORWARD: &str = r#"
import json, sys
import numpy as np
from safetensors import safe_open
from safetensors.numpy import load_file

path = sys.argv[1]
t = load_file(path)
with safe_open(path, framework="np") as f:
    meta = f.metadata()
arch = json.loads(meta["architecture"])
sizes = arch["sizes"]
act = {
    "relu": lambda z: np.maximum(z, 0.0),
    "leaky-relu": lambda z: np.where(z > 0.0, z, 0.01 * z),
    "softplus": lambda z: np.where(z > 36.0, z, np.log1p(np.exp(np.minimum(z, 36.0)))),
    "tanh": np.tanh,
}[arch["activation"]]
out = []
for x in json.load(sys.stdin):
    x = np.array(x, dtype=np.float64)
    phi = x if arch["features"] == "state" else np.concatenate(([np.cos(x[0]), np.sin(x[0])], x[1:]))
    a = phi * t["input.scale"] + t["input.bias"]
    for l in range(len(sizes) - 1):
        assert t[f"layers.{l}.weight"].dtype == np.float64
        z = t[f"layers.{l}.weight"] @ a + t[f"layers.{l}.bias"]
        a = z if l == len(sizes) - 2 else act(z)
    out.append([float(v) for v in a])
print(json.dumps(out))
"#;

#[test]
fn python_with_numpy_and_safetensors_computes_the_same_actions() {
    let test = "python_with_numpy_and_safetensors_computes_the_same_actions";
    let Some(py) = python_or_skip(test, "numpy, safetensors") else {
        return;
    };
    let states = serde_json::to_string(&STATES).unwrap();
    let mut cases = vec![("trained".to_string(), trained(1).remove(0))];
    cases.extend(variants());
    for (name, learner) in cases {
        let dir = run_dir(&format!("py-{name}"), std::slice::from_ref(&learner));
        let file = export(&dir, None);
        let out = run_python(&py, &["-c", PY_FORWARD, file.to_str().unwrap()], &states);
        let actions: Vec<Vec<f64>> = serde_json::from_str(&out).unwrap();
        assert_eq!(actions.len(), STATES.len());
        let mut policy = learner.policy();
        for (x, v) in STATES.iter().zip(&actions) {
            let mut u = [0.0];
            policy.mean_action(x, &mut u);
            assert!(
                (u[0] - v[0]).abs() <= 1e-12,
                "{name} at {x:?}: Rust {u:?}, Python {v:?}"
            );
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

/// smtgps's own evaluation of `policy` (the sampler's: a noiseless rollout from each task's
/// condition): per task of `run.task_order`, (final |wrap θ|, gymnasium's cost).
fn smtgps_evaluation(config: &Config, policy: &GlobalPolicy) -> Vec<(f64, f64)> {
    let mut env = make_env(config).unwrap();
    let conditions = config.conditions();
    config
        .run()
        .task_order
        .iter()
        .map(|&c| {
            let condition = &conditions[c];
            let cost = make_cost(config, condition);
            let mut p = policy.clone();
            let tr = rollout_actor(env.as_mut(), condition, &mut p, None, cost.as_ref()).unwrap();
            (
                env.goal_error(tr.final_state()),
                env.benchmark_cost(&tr.xs, &tr.us).unwrap(),
            )
        })
        .collect()
}

/// `scripts/gym_eval.py --json` on `file`: per task, (final |θ|, cost, trained).
fn gym_eval(py: &Path, file: &Path) -> Vec<(f64, f64, bool)> {
    let script = repo().join("scripts/gym_eval.py");
    let out = run_python(
        py,
        &[script.to_str().unwrap(), file.to_str().unwrap(), "--json"],
        "",
    );
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    v["tasks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| {
            (
                t["final_abs_theta"].as_f64().unwrap(),
                t["cost"].as_f64().unwrap(),
                t["trained"].as_bool().unwrap(),
            )
        })
        .collect()
}

/// Checks gym_eval's rows against smtgps's; returns the largest differences (|θ|, relative cost).
fn compare(name: &str, gym: &[(f64, f64, bool)], ours: &[(f64, f64)]) -> (f64, f64) {
    assert_eq!(gym.len(), ours.len(), "{name}: one row per task");
    let (mut dth, mut dcost) = (0.0f64, 0.0f64);
    for (k, ((g_th, g_cost, _), (th, cost))) in gym.iter().zip(ours).enumerate() {
        dth = dth.max((g_th - th).abs());
        dcost = dcost.max((g_cost - cost).abs() / cost.abs().max(1.0));
        assert!(
            (g_th - th).abs() <= 1e-6 && (g_cost - cost).abs() <= 1e-6 * cost.abs().max(1.0),
            "{name}, task {}: gymnasium final |θ| {g_th}, cost {g_cost}; smtgps {th}, {cost}",
            k + 1
        );
    }
    (dth, dcost)
}

#[test]
fn gymnasium_pendulum_finds_smtgps_own_evaluation() {
    let test = "gymnasium_pendulum_finds_smtgps_own_evaluation";
    let Some(py) = python_or_skip(test, "numpy, gymnasium") else {
        return;
    };
    let config = pendulum_config();
    let learners = trained(2);
    let dir = run_dir("gym", &learners);
    // (name, policy, its run directory, --task, the tasks it was trained on)
    let mut cases: Vec<(String, PolicyLearner, PathBuf, Option<usize>, usize)> = vec![
        (
            "trained, task 1".into(),
            learners[0].clone(),
            dir.clone(),
            Some(1),
            1,
        ),
        (
            "trained, task 2".into(),
            learners[1].clone(),
            dir.clone(),
            None,
            2,
        ),
    ];
    // Untrained ones too: they spin and saturate (speed and torque clipping at work).
    for (name, learner) in variants() {
        if name.starts_with("LeakyRelu") || name.starts_with("Tanh") {
            let d = run_dir(&format!("gym-{name}"), std::slice::from_ref(&learner));
            cases.push((name, learner, d, None, 1));
        }
    }
    for (name, learner, dir, task, trained_tasks) in &cases {
        let file = export(dir, *task);
        let gym = gym_eval(&py, &file);
        let ours = smtgps_evaluation(&config, &learner.policy());
        for (k, g) in gym.iter().enumerate() {
            assert_eq!(
                g.2,
                k < *trained_tasks,
                "{name}: task {} trained flag",
                k + 1
            );
        }
        let (dth, dcost) = compare(name, &gym, &ours);
        eprintln!("{name}: max |Δ final θ| {dth:.2e} rad, max relative Δ cost {dcost:.2e}");
    }
    for (_, _, dir, _, _) in cases {
        let _ = std::fs::remove_dir_all(dir);
    }
}

/// A finished run's export against its own results.csv and smtgps's evaluation at full
/// precision, side by side: `SMTGPS_EXPORT_CHECK_RUN=/tmp/exp-s1 cargo test --release -p
/// smtgps --test export -- --ignored --nocapture`.
#[test]
#[ignore = "needs a finished run: SMTGPS_EXPORT_CHECK_RUN=<run dir>"]
fn a_finished_run_matches_gymnasium() {
    let dir = PathBuf::from(
        std::env::var_os("SMTGPS_EXPORT_CHECK_RUN").expect("SMTGPS_EXPORT_CHECK_RUN=<run dir>"),
    );
    let py = python("numpy, gymnasium").unwrap();
    let config = Config::load(dir.join("config.toml")).unwrap();
    let tasks = config.run().task_order.len();
    let out = scratch("finished");
    let file = out.join("policy.safetensors");
    let o = Command::new(env!("CARGO_BIN_EXE_smtgps"))
        .arg("export")
        .arg(&dir)
        .arg("-o")
        .arg(&file)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    print!("{}", String::from_utf8_lossy(&o.stdout));
    let learner =
        PolicyLearner::load(&dir.join(format!("learner-after-task{tasks}.bin")), None).unwrap();
    let ours = smtgps_evaluation(&config, &learner.policy());
    let gym = gym_eval(&py, &file);
    // results.csv: the global rows after the last task.
    let csv = std::fs::read_to_string(dir.join("results.csv")).unwrap();
    let mut lines = csv.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| head.iter().position(|h| *h == name).unwrap();
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    let last = (tasks - 1).to_string();
    let csv_rows: Vec<(f64, f64)> = rows
        .iter()
        .filter(|r| r[col("after_task")] == last && r[col("controller")] == "global")
        .map(|r| {
            (
                r[col("final_goal_error")].parse().unwrap(),
                r[col("benchmark_cost")].parse().unwrap(),
            )
        })
        .collect();
    println!(
        "task | results.csv final |θ|, cost | smtgps (full precision) | gym_eval.py | Δθ gym−smtgps, Δcost"
    );
    let (mut dth_csv, mut dcost_csv) = (0.0f64, 0.0f64);
    for k in 0..tasks {
        let (c_th, c_cost) = csv_rows[k];
        let (s_th, s_cost) = ours[k];
        let (g_th, g_cost, _) = gym[k];
        dth_csv = dth_csv.max((g_th - c_th).abs());
        dcost_csv = dcost_csv.max((g_cost - c_cost).abs() / c_cost);
        println!(
            "{} | {c_th:.6}, {c_cost:.6} | {s_th:.12}, {s_cost:.9} | {g_th:.12}, {g_cost:.9} | {:.1e}, {:.1e}",
            k + 1,
            g_th - s_th,
            g_cost - s_cost
        );
    }
    let (dth, dcost) = compare("finished run", &gym, &ours);
    println!(
        "max |Δθ| gym vs smtgps {dth:.1e} rad, relative cost {dcost:.1e}; gym vs results.csv \
         (6 decimals) {dth_csv:.1e} rad, relative cost {dcost_csv:.1e}"
    );
    assert!(dth_csv <= 1e-6 && dcost_csv <= 1e-6);
    std::fs::remove_dir_all(&out).unwrap();
}
