//! A study of the global policy on the pendulum: Algorithm 2 in one process (the same library
//! calls as the `smtgps run` pipeline, which reproduces them exactly), with the choices that
//! decide whether the policy alone can swing up exposed as environment variables, and several
//! seeds in one go. It exists to reproduce the measurements behind the open question of issue 5
//! ("after the last task the global policy alone succeeds on all four").
//!
//! ```text
//! cargo run --release -p smtgps-shared --example policy_study -- configs/pendulum.toml
//! SEEDS=1,2,3,4,5 OBS=trig WARM=1 cargo run --release -p smtgps-shared --example policy_study
//! ```
//!
//! Knobs (unset = the config's value):
//! - `SEEDS` run seeds, comma-separated (default: the config's `run.seed`)
//! - `MIN_ITERATIONS`, `SAMPLES`, `KL_STEP`, `FINAL_MULTIPLIER`, `W_V` the local optimiser's
//!   `ilqr.min_iterations`, `ilqr.samples`, `ilqr.kl_step`, `cost.final_multiplier`, `cost.w_v`
//! - `LOCAL_SUCCESS` success angle / π the local optimiser must reach (the task keeps 0.1);
//!   `LOCAL_MAX_SPEED` it must also end with |θ̇_T| below this (rad/s)
//! - `WARM=1` start each task's local controller from the previous task's final one
//! - `STEPS`, `LAMBDA`, `WEIGHT_DECAY`, `LR`, `BATCH` the learner's settings
//! - `OBS` policy observation: `state` ([θ, θ̇], default), `trig` ([cos θ, sin θ, θ̇], gymnasium's),
//!   `state+time` / `trig+time` (t/T appended)
//! - `JOINT=1` after each task train a fresh policy on every task's D_m at once (the batch upper
//!   bound: no sequence, no EWC)
//! - the angle term of the cost is the config's `cost.angle`
//! - the cross-entropy search before the local loop is the config's `[search]` section
//!   (`configs/pendulum.toml` turns it on)
//! - `HEURISTIC_VAR=v` start each task's local controller from a hand-made energy-pumping +
//!   PD swing-up-and-hold controller (C = v · I; with v = 0.001 its samples succeed at once and
//!   it is the task's local controller): not part of any algorithm, a yardstick for what the
//!   learner does with local controllers that hold the pendulum upright
//! - `DAGGER=r` after a task's training, `r` rounds of: policy rollouts on the task (the
//!   noiseless one and `DAGGER_NOISY` with the policy's noise × `DAGGER_SCALE`, defaults 10, 1), relabelled with the
//!   local controller and added to the task's data, then training again
//! - `COLLECT` extra rollouts of the solved controller for D_m (default the config's
//!   `pipeline.collect_samples`); `VERBOSE=1` per-task detail, the teacher's state, gains,
//!   label and precision at a few steps of its first sample, and a hold test of the policy
//! - `AUGMENT=c`, `AUGMENT_STD=s_θ,s_θ̇`: c perturbed copies of D_m labelled by the local
//!   controller's feedback (`TaskData::perturbed`)
//! - `DROP_LAST=d`: leave out D_m's labels of the last d steps of every sample

mod support;

use std::error::Error;
use std::f64::consts::PI;
use std::path::PathBuf;

use smtgps_shared::config::Config;
use smtgps_shared::cost::wrap_angle as wrap;
use smtgps_shared::local::controller::LinearGaussianController;
use smtgps_shared::local::rollout::RolloutId;
use smtgps_shared::local::trajectory::{Actor, Trajectory, rollout_actor};
use smtgps_shared::method::experiment::{make_cost, make_env, starting_controller};
use smtgps_shared::policy::{GlobalPolicy, PolicyLearner, TaskData};
use support::StudyTask;

/// The environment with a stricter success test for the local optimiser: |θ̇_T| < `max_speed` too.
struct SlowArrival {
    env: Box<dyn smtgps_sim::env::Environment>,
    max_speed: f64,
}

impl smtgps_sim::env::Environment for SlowArrival {
    fn dims(&self) -> smtgps_sim::env::Dims {
        self.env.dims()
    }
    fn condition_len(&self) -> usize {
        self.env.condition_len()
    }
    fn reset(&mut self, c: &[f64]) -> std::result::Result<(), smtgps_sim::env::SimError> {
        self.env.reset(c)
    }
    fn step(&mut self, u: &[f64]) -> std::result::Result<(), smtgps_sim::env::SimError> {
        self.env.step(u)
    }
    fn observe(&self, x: &mut [f64]) -> std::result::Result<(), smtgps_sim::env::SimError> {
        self.env.observe(x)
    }
    fn is_success(&self, x: &[f64]) -> bool {
        self.env.is_success(x) && x[1].abs() < self.max_speed
    }
    fn goal_error(&self, x: &[f64]) -> f64 {
        self.env.goal_error(x)
    }
}

/// u = −(40 wrap(θ) + 10 θ̇)/3 within 0.3 rad of upright; clipped to ±2. Returned as the
/// time-varying linear-Gaussian controller of its linearisation along its own nominal path
/// (K = the PD's gain where it is unsaturated, 0 elsewhere), C = var · I.
fn heuristic_controller(
    shape: smtgps_shared::shape::Shape,
    cond: &[f64],
    var: f64,
) -> LinearGaussianController {
    let mut c = LinearGaussianController::zero(shape, var);
    let (mut th, mut v) = (cond[0], cond[1]);
    for t in 0..shape.t {
        let w = wrap(th);
        let e = 0.5 * v * v + 15.0 * th.cos();
        let (u, gain) = if w.abs() < 0.3 {
            let raw = -(40.0 * w + 10.0 * v) / 3.0;
            if raw.abs() < 2.0 {
                (raw, [-40.0 / 3.0, -10.0 / 3.0])
            } else {
                (raw.clamp(-2.0, 2.0), [0.0, 0.0])
            }
        } else {
            let dir = if v.abs() > 1e-6 { v.signum() } else { 1.0 };
            (2.0 * dir * if e < 15.0 { 1.0 } else { -1.0 }, [0.0, 0.0])
        };
        // u = K x + k with x the unwrapped state: k absorbs the wrap offset.
        c.gain[t * 2] = gain[0];
        c.gain[t * 2 + 1] = gain[1];
        c.bias[t] = u - gain[0] * th - gain[1] * v;
        v = (v + (15.0 * th.sin() + 3.0 * u) * 0.05).clamp(-8.0, 8.0);
        th += v * 0.05;
    }
    c
}

type Result<T> = std::result::Result<T, Box<dyn Error>>;

fn knob<T: std::str::FromStr>(name: &str) -> Option<T> {
    std::env::var(name).ok().and_then(|v| v.parse().ok())
}

/// What the policy sees.
#[derive(Clone, Copy)]
struct Observation {
    trig: bool,
    time: bool,
}

impl Observation {
    fn dim(self) -> usize {
        2 + self.trig as usize + self.time as usize
    }

    fn write(self, x: &[f64], t: usize, horizon: usize, out: &mut Vec<f64>) {
        out.clear();
        if self.trig {
            out.extend_from_slice(&[x[0].cos(), x[0].sin(), x[1]]);
        } else {
            out.extend_from_slice(x);
        }
        if self.time {
            out.push(t as f64 / horizon as f64);
        }
    }

    /// D_m with its observations mapped (the targets and precisions are unchanged).
    fn map(self, data: TaskData, horizon: usize) -> Result<TaskData> {
        let dx = data.d_obs;
        let mut obs = Vec::with_capacity(data.len() * self.dim());
        let mut row = Vec::new();
        for (j, x) in data.obs.chunks_exact(dx).enumerate() {
            self.write(x, j % horizon, horizon, &mut row);
            obs.extend_from_slice(&row);
        }
        Ok(TaskData::new(
            self.dim(),
            data.du,
            obs,
            data.targets,
            data.precision,
        )?)
    }
}

/// The global policy behind the observation map, as a rollout actor.
struct Observed {
    policy: GlobalPolicy,
    obs: Observation,
    horizon: usize,
    row: Vec<f64>,
}

impl Actor for Observed {
    fn dims(&self) -> (Option<usize>, usize, usize) {
        (None, 2, self.policy.du())
    }

    fn act(&mut self, t: usize, x: &[f64], xi: Option<&[f64]>, u: &mut [f64]) {
        self.obs.write(x, t, self.horizon, &mut self.row);
        self.policy.act(&self.row, xi, u);
    }
}

struct Knobs {
    warm: bool,
    joint: bool,
    verbose: bool,
    collect: u64,
    local_success: Option<f64>,
    local_max_speed: f64,
    heuristic_var: Option<f64>,
    obs: Observation,
}

/// One seed of Algorithm 2; returns how many tasks the policy alone solves after the last.
fn run(base: &Config, seed: u64, k: &Knobs) -> Result<usize> {
    let mut config = base.clone();
    let mut local_config = base.clone();
    if let (Config::Pendulum(c), Config::Pendulum(l)) = (&mut config, &mut local_config) {
        if let Some(s) = k.local_success {
            l.env.success_angle_over_pi = s;
        }
        l.cost = c.cost.clone();
    } else {
        return Err("this study is for the pendulum config".into());
    }
    let mut env = make_env(&config)?;
    let mut local_env: Box<dyn smtgps_sim::env::Environment> = Box::new(SlowArrival {
        env: make_env(&local_config)?,
        max_speed: k.local_max_speed,
    });
    let d = env.dims();
    let ilqr = config.ilqr().clone();
    let limits = config.action_limits();
    let policy_config = config.policy().clone();
    let relabel = config.policy().relabel();
    let mut learner = PolicyLearner::new(k.obs.dim(), d.du, policy_config.clone())?;
    let conditions = config.conditions();
    let order = config.run().task_order.clone();
    let mut previous: Option<LinearGaussianController> = None;
    let mut all: Vec<TaskData> = Vec::new();
    let mut solved = 0;
    for (task, &ci) in order.iter().enumerate() {
        let cond = conditions[ci].clone();
        let cost = make_cost(&config, &cond);
        let study_task = StudyTask {
            cond: &cond,
            cost: cost.as_ref(),
            index: task as u64,
        };
        let mut init = match (&previous, k.warm) {
            (Some(p), true) => p.clone(),
            _ => starting_controller(&config, env.as_mut(), &cond, seed, task as u64)?,
        };
        if let Some(var) = k.heuristic_var {
            init = heuristic_controller(init.shape, &cond, var);
        }
        let r = study_task.solve(&config, local_env.as_mut(), init, seed)?;
        previous = Some(r.controller.clone());
        let first = RolloutId {
            run_seed: seed,
            task: task as u64,
            iteration: r.iterations.len() as u64 - 1,
            sample: ilqr.samples as u64,
        };
        let samples = collect_samples(&ilqr, env.as_mut(), &study_task, &r, first, k)?;
        let good: Vec<Trajectory> = samples
            .iter()
            .filter(|s| ilqr.succeeds(env.as_ref(), &s.xs, d.dx))
            .cloned()
            .collect();
        if k.verbose {
            print_task_summary(task, &cond, &r, &good, &samples, d.horizon);
            let c = &r.controller;
            for t in [50, 60, 70, 80, 90, 99] {
                let x = good[0].x(t);
                let mut u = [0.0];
                c.action(t, x, None, &mut u);
                println!(
                    "    teacher t {t}: x [{:+.3}, {:+.3}], K [{:+.2}, {:+.2}], u* {:+.3}, P {:.3e}",
                    x[0],
                    x[1],
                    c.gain[t * 2],
                    c.gain[t * 2 + 1],
                    u[0],
                    c.inv_covar[t]
                );
            }
        }
        if good.is_empty() {
            continue;
        }
        let mut data = TaskData::from_samples(&good, &r.controller)?;
        if let (Some(copies), Some(std)) =
            (knob::<usize>("AUGMENT"), std::env::var("AUGMENT_STD").ok())
        {
            let std: Vec<f64> = std.split(',').map(|v| v.parse().unwrap()).collect();
            let mut rng = smtgps_shared::rng::Rng::new(seed ^ 0xA06);
            let extra = TaskData::perturbed(&good, &r.controller, &std, copies, &mut rng)?;
            data = TaskData::merged(&[&data, &extra])?;
        }
        data.clip_targets(&limits)?;
        if let Some(drop) = knob::<usize>("DROP_LAST") {
            // The points at t ≥ T − drop of every sample (sample-major, T points each).
            let t_len = d.horizon;
            let late: Vec<usize> = (0..data.len())
                .filter(|i| i % t_len >= t_len - drop)
                .collect();
            data = data.without(&late).ok_or("DROP_LAST leaves no point")?;
        }
        let data = k.obs.map(data, d.horizon)?;
        all.push(data.clone());
        if k.joint {
            let parts: Vec<&TaskData> = all.iter().collect();
            learner = PolicyLearner::new(k.obs.dim(), d.du, policy_config.clone())?;
            learner.train_task(&TaskData::merged(&parts)?)?;
        } else if relabel.rounds > 0 {
            if k.obs.trig || k.obs.time {
                return Err("relabelling runs on the policy's own features: use OBS=state".into());
            }
            study_task.train_relabelled(
                &config,
                &mut learner,
                &data,
                env.as_mut(),
                &r.controller,
                seed,
            )?;
        } else {
            learner.train_task(&data)?;
        }
        solved = evaluate_policy(&config, env.as_mut(), &learner, &order[..=task], k)?;
    }
    Ok(solved)
}

/// The solved task's samples plus `COLLECT` extra rollouts of its controller (with C = v · I
/// under `COLLECT_VAR=v`), the first of them `first`.
fn collect_samples(
    ilqr: &smtgps_shared::local::config::IlqrConfig,
    env: &mut dyn smtgps_sim::env::Environment,
    task: &StudyTask<'_>,
    r: &smtgps_shared::local::ilqr::ConditionResult,
    first: RolloutId,
    k: &Knobs,
) -> Result<Vec<Trajectory>> {
    let collector = match knob::<f64>("COLLECT_VAR") {
        Some(v) => {
            let mut c = LinearGaussianController::zero(r.controller.shape, v);
            c.gain.copy_from_slice(&r.controller.gain);
            c.bias.copy_from_slice(&r.controller.bias);
            c
        }
        None => r.controller.clone(),
    };
    Ok(task.samples_and_more(
        env,
        &r.samples,
        &collector,
        ilqr.noise_smoothing,
        first,
        k.collect as usize,
    )?)
}

/// Prints the `VERBOSE` line of task `task`: its local result, D_m's share of the samples and
/// the step from which the samples stay upright, on average.
fn print_task_summary(
    task: usize,
    cond: &[f64],
    r: &smtgps_shared::local::ilqr::ConditionResult,
    good: &[Trajectory],
    samples: &[Trajectory],
    horizon: usize,
) {
    let upright_from = samples
        .iter()
        .map(|s| {
            (0..horizon)
                .rev()
                .take_while(|&t| wrap(s.x(t)[0]).abs() < 0.1 * PI)
                .last()
                .unwrap_or(horizon) as f64
        })
        .sum::<f64>()
        / samples.len() as f64;
    println!(
        "  task {task} (θ0 {:.2}π): local solved {} after {} iterations, D_m {}/{}, upright from step {upright_from:.1} on average",
        cond[0] / PI,
        r.succeeded,
        r.iterations.len(),
        good.len(),
        samples.len()
    );
}

/// How many of `tasks` (indices into the conditions, the last the one just learned) the policy
/// alone solves; under `VERBOSE` prints them and the hold test.
fn evaluate_policy(
    config: &Config,
    env: &mut dyn smtgps_sim::env::Environment,
    learner: &PolicyLearner,
    tasks: &[usize],
    k: &Knobs,
) -> Result<usize> {
    let conditions = config.conditions();
    let task = tasks.len() - 1;
    let horizon = env.dims().horizon;
    let mut actor = Observed {
        policy: learner.policy(),
        obs: k.obs,
        horizon,
        row: Vec::new(),
    };
    let mut solved = 0;
    let mut line = String::new();
    for &cj in tasks {
        let c = &conditions[cj];
        let cost = make_cost(config, c);
        let tr = rollout_actor(env, c, &mut actor, None, cost.as_ref())?;
        let th = wrap(tr.final_state()[0]);
        solved += (th.abs() < 0.1 * PI) as usize;
        line += &format!(" θ_T {:+.3}π", th / PI);
    }
    if k.verbose {
        println!(
            "    policy after task {task}: {solved}/{} ({line} )",
            task + 1
        );
        print_hold_test(config, env, &mut actor, horizon)?;
    }
    Ok(solved)
}

/// Prints the hold test: the policy started near upright, at rest, and its largest |θ|.
fn print_hold_test(
    config: &Config,
    env: &mut dyn smtgps_sim::env::Environment,
    actor: &mut Observed,
    horizon: usize,
) -> Result<()> {
    let mut hold = String::new();
    for th0 in [0.02, 0.05, -0.05] {
        let c = [th0 * PI, 0.0];
        let cost = make_cost(config, &c);
        let tr = rollout_actor(env, &c, actor, None, cost.as_ref())?;
        let worst = (0..horizon)
            .map(|t| wrap(tr.x(t)[0]).abs())
            .fold(0.0, f64::max);
        hold += &format!(" from {th0}π: max |θ| {:.2}π;", worst / PI);
    }
    println!("    hold test (policy started near upright, at rest):{hold}");
    Ok(())
}

fn main() -> Result<()> {
    let path: PathBuf = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "configs/pendulum.toml".into())
        .into();
    let mut config = Config::load(&path)?;
    let Config::Pendulum(c) = &mut config else {
        return Err(format!("{}: this study is for the pendulum", path.display()).into());
    };
    macro_rules! set {
        ($field:expr, $name:literal) => {
            if let Some(v) = knob($name) {
                $field = v;
            }
        };
    }
    set!(c.ilqr.min_iterations, "MIN_ITERATIONS");
    set!(c.ilqr.samples, "SAMPLES");
    set!(c.ilqr.kl_step, "KL_STEP");
    set!(c.cost.final_multiplier, "FINAL_MULTIPLIER");
    set!(c.cost.w_v, "W_V");
    set!(c.policy.steps_per_task, "STEPS");
    set!(c.policy.ewc_lambda, "LAMBDA");
    set!(c.policy.weight_decay, "WEIGHT_DECAY");
    set!(c.policy.lr, "LR");
    set!(c.policy.batch_size, "BATCH");
    set!(c.policy.relabel_rounds, "RELABEL_ROUNDS");
    set!(c.policy.relabel_rollouts, "RELABEL_ROLLOUTS");
    set!(c.policy.relabel_noise, "RELABEL_NOISE");
    set!(c.policy.relabel_steps, "RELABEL_STEPS");
    let obs = std::env::var("OBS").unwrap_or_else(|_| "state".into());
    let k = Knobs {
        warm: knob::<u8>("WARM").unwrap_or(0) > 0,
        joint: knob::<u8>("JOINT").unwrap_or(0) > 0,
        verbose: knob::<u8>("VERBOSE").unwrap_or(0) > 0,
        collect: knob("COLLECT").unwrap_or(c.pipeline.collect_samples as u64),
        local_success: knob("LOCAL_SUCCESS"),
        local_max_speed: knob("LOCAL_MAX_SPEED").unwrap_or(f64::INFINITY),
        heuristic_var: knob("HEURISTIC_VAR"),
        obs: Observation {
            trig: obs.starts_with("trig"),
            time: obs.ends_with("+time"),
        },
    };
    if !matches!(obs.as_str(), "state" | "trig" | "state+time" | "trig+time") {
        return Err(format!("OBS = {obs}: expected state, trig, state+time or trig+time").into());
    }
    let seeds: Vec<u64> = match std::env::var("SEEDS") {
        Ok(s) => s
            .split(',')
            .map(|v| v.trim().parse())
            .collect::<std::result::Result<_, _>>()
            .map_err(|e| format!("SEEDS = {s}: {e}"))?,
        Err(_) => vec![config.run().seed],
    };
    let tasks = config.run().task_order.len();
    let mut line = String::new();
    for seed in seeds {
        if k.verbose {
            println!("seed {seed}");
        }
        let solved = run(&config, seed, &k)?;
        line += &format!(" {solved}/{tasks}");
    }
    println!("policy alone succeeds after the last task, per seed:{line}");
    Ok(())
}
