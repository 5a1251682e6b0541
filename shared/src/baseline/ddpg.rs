//! DDPG (deep deterministic policy gradient, Lillicrap et al. 2016), the paper's model-free
//! baseline on the pendulum (docs/design.md §7, Table II), built on the project's MLP.
//!
//! - Actor a = a_max · tanh(μ_φ(o)), critic Q_w(o, a), each an MLP with ReLU hidden layers,
//!   each with a target copy moved by Polyak averaging (τ).
//! - A replay buffer holds every transition of every task (the paper replays all samples).
//! - Exploration: Gaussian action noise of `noise_std` × a_max, clipped to the limit.
//! - Per environment step after `learning_starts`: one critic step on
//!   ½ (Q(o, a) − r − γ Q'(o', a'(o')))² and one actor step on −Q(o, a(o)), Adam on each (the
//!   zoo's `train_freq = 1`, `gradient_steps = 1`; time-limit ends are not terminal).
//! - The reward is gymnasium's Pendulum-v1 reward, −(wrap(θ)² + 0.1 θ̇² + 0.001 u²) with u
//!   clipped, of the state the action is taken in, so returns compare with gymnasium users'.
//!
//! The defaults of `configs/pendulum-ddpg.toml` follow rl-baselines3-zoo's Pendulum-v1 entry for
//! DDPG (γ 0.98, buffer 200,000, learning starts 10,000, noise 0.1, learning rate 1e-3,
//! net [400, 300], batch 256 as stable-baselines3's default).

use serde::Deserialize;

use crate::policy::{Activation, Adam, AdamParams, MlpLayout, PolicyError, Workspace};
use crate::rng::Rng;
use smtgps_sim::params::{ParamError, positive};

/// `[ddpg]`: the agent's and the schedule's settings.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DdpgConfig {
    /// Hidden widths of the actor.
    pub actor_hidden: Vec<usize>,
    /// Hidden widths of the critic.
    pub critic_hidden: Vec<usize>,
    /// Adam's learning rate of both networks.
    pub learning_rate: f64,
    /// Discount γ.
    pub gamma: f64,
    /// Polyak factor τ of the target networks.
    pub tau: f64,
    /// Minibatch size.
    pub batch_size: usize,
    /// Transitions the replay buffer keeps (the oldest are dropped).
    pub buffer_size: usize,
    /// Steps of uniform random actions before learning starts.
    pub learning_starts: usize,
    /// σ of the Gaussian action noise, × the action limit.
    pub noise_std: f64,
    /// Environment steps per episode.
    pub episode_steps: usize,
    /// Environment steps per task.
    pub steps_per_task: usize,
    /// Where episodes start: "conditions" (each task's condition) or "random" (gymnasium's
    /// θ ~ U[−π, π], θ̇ ~ U[−1, 1]).
    pub starts: Starts,
    /// Episodes of the random-start evaluation after each task (gymnasium's protocol).
    pub eval_episodes: usize,
    /// Seed of the weights, the noise and the minibatches.
    pub seed: u64,
}

/// Where training episodes start.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Starts {
    /// At the task's condition.
    Conditions,
    /// Gymnasium's random start.
    Random,
}

impl DdpgConfig {
    /// Checks every value's range; the error names the key.
    pub fn validate(&self) -> Result<(), ParamError> {
        for (key, v) in [
            ("learning_rate", self.learning_rate),
            ("tau", self.tau),
            ("noise_std", self.noise_std),
        ] {
            positive(key, v)?;
        }
        if !(self.gamma > 0.0 && self.gamma < 1.0) {
            return Err(ParamError::new("gamma", self.gamma, "must be in (0, 1)"));
        }
        if self.tau > 1.0 {
            return Err(ParamError::new("tau", self.tau, "must be in (0, 1]"));
        }
        for (key, v) in [
            ("batch_size", self.batch_size),
            ("buffer_size", self.buffer_size),
            ("episode_steps", self.episode_steps),
            ("steps_per_task", self.steps_per_task),
        ] {
            if v == 0 {
                return Err(ParamError::new(key, 0, "must be >= 1"));
            }
        }
        if self.buffer_size < self.batch_size {
            return Err(ParamError::new(
                "buffer_size",
                self.buffer_size,
                format!("must be >= batch_size ({})", self.batch_size),
            ));
        }
        for (key, h) in [
            ("actor_hidden", &self.actor_hidden),
            ("critic_hidden", &self.critic_hidden),
        ] {
            if h.is_empty() || h.contains(&0) {
                return Err(ParamError::new(
                    key,
                    format!("{h:?}"),
                    "must list one or more widths >= 1",
                ));
            }
        }
        Ok(())
    }
}

/// Every transition seen, up to a capacity (a ring).
#[derive(Debug, Clone)]
pub struct ReplayBuffer {
    d_obs: usize,
    d_act: usize,
    cap: usize,
    len: usize,
    next: usize,
    obs: Vec<f64>,
    act: Vec<f64>,
    reward: Vec<f64>,
    next_obs: Vec<f64>,
}

impl ReplayBuffer {
    /// An empty buffer for `cap` transitions.
    pub fn new(d_obs: usize, d_act: usize, cap: usize) -> Self {
        Self {
            d_obs,
            d_act,
            cap,
            len: 0,
            next: 0,
            obs: vec![0.0; cap * d_obs],
            act: vec![0.0; cap * d_act],
            reward: vec![0.0; cap],
            next_obs: vec![0.0; cap * d_obs],
        }
    }

    /// Transitions held.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether it holds none.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Adds (o, a, r, o'), dropping the oldest when full.
    pub fn push(&mut self, obs: &[f64], act: &[f64], reward: f64, next_obs: &[f64]) {
        let (i, o, a) = (self.next, self.d_obs, self.d_act);
        self.obs[i * o..(i + 1) * o].copy_from_slice(obs);
        self.act[i * a..(i + 1) * a].copy_from_slice(act);
        self.reward[i] = reward;
        self.next_obs[i * o..(i + 1) * o].copy_from_slice(next_obs);
        self.next = (i + 1) % self.cap;
        self.len = (self.len + 1).min(self.cap);
    }
}

/// The agent: actor, critic, their targets and optimisers, and batch buffers.
#[derive(Debug, Clone)]
pub struct Ddpg {
    actor: MlpLayout,
    critic: MlpLayout,
    /// φ.
    pub actor_theta: Vec<f64>,
    /// w.
    pub critic_theta: Vec<f64>,
    actor_target: Vec<f64>,
    critic_target: Vec<f64>,
    actor_adam: Adam,
    critic_adam: Adam,
    actor_ws: Workspace,
    critic_ws: Workspace,
    max_action: Vec<f64>,
    gamma: f64,
    tau: f64,
    batch: usize,
    scratch: (Vec<f64>, Vec<f64>),
    grad_actor: Vec<f64>,
    grad_critic: Vec<f64>,
    input_grad: Vec<f64>,
    targets: Vec<f64>,
    /// The minibatch: its indices into the buffer, (o, a, o') rows, and the actor's μ.
    picks: Vec<usize>,
    batch_obs: Vec<f64>,
    batch_act: Vec<f64>,
    batch_next: Vec<f64>,
    mu: Vec<f64>,
}

/// Weights ~ N(0, 1 / fan-in) (LeCun), biases 0.
fn init(layout: &MlpLayout, rng: &mut Rng) -> Vec<f64> {
    let mut theta = vec![0.0; layout.n_params()];
    for l in 0..layout.n_layers() {
        let std = 1.0 / (layout.sizes()[l] as f64).sqrt();
        for w in &mut theta[layout.weight_range(l)] {
            *w = std * rng.normal();
        }
    }
    theta
}

impl Ddpg {
    /// An agent for observations of `d_obs` and actions bounded by `max_action`.
    pub fn new(
        d_obs: usize,
        max_action: &[f64],
        config: &DdpgConfig,
        rng: &mut Rng,
    ) -> Result<Self, PolicyError> {
        let du = max_action.len();
        let sizes = |input: usize, hidden: &[usize], output: usize| {
            let mut s = vec![input];
            s.extend_from_slice(hidden);
            s.push(output);
            s
        };
        let actor =
            MlpLayout::with_activation(&sizes(d_obs, &config.actor_hidden, du), Activation::Relu)?;
        let critic = MlpLayout::with_activation(
            &sizes(d_obs + du, &config.critic_hidden, 1),
            Activation::Relu,
        )?;
        let actor_theta = init(&actor, rng);
        let critic_theta = init(&critic, rng);
        let adam = AdamParams {
            lr: config.learning_rate,
            ..AdamParams::default()
        };
        let b = config.batch_size;
        let width = actor.max_width().max(critic.max_width());
        Ok(Self {
            actor_ws: Workspace::new(&actor, b),
            critic_ws: Workspace::new(&critic, b),
            actor_adam: Adam::new(adam, actor.n_params()),
            critic_adam: Adam::new(adam, critic.n_params()),
            grad_actor: vec![0.0; actor.n_params()],
            grad_critic: vec![0.0; critic.n_params()],
            input_grad: vec![0.0; b * (d_obs + du)],
            targets: vec![0.0; b],
            picks: vec![0; b],
            batch_obs: vec![0.0; b * d_obs],
            batch_act: vec![0.0; b * du],
            batch_next: vec![0.0; b * d_obs],
            mu: vec![0.0; b * du],
            actor_target: actor_theta.clone(),
            critic_target: critic_theta.clone(),
            actor_theta,
            critic_theta,
            actor,
            critic,
            max_action: max_action.to_vec(),
            gamma: config.gamma,
            tau: config.tau,
            batch: b,
            scratch: (vec![0.0; width], vec![0.0; width]),
        })
    }

    /// The actor's action a_max · tanh(μ_φ(o)), into `u`.
    pub fn act(&mut self, obs: &[f64], u: &mut [f64]) {
        let (a, b) = &mut self.scratch;
        self.actor.forward_one(&self.actor_theta, obs, u, a, b);
        for (u, m) in u.iter_mut().zip(&self.max_action) {
            *u = m * u.tanh();
        }
    }

    /// Q_w(o, a) of one point.
    pub fn q(&mut self, obs: &[f64], act: &[f64]) -> f64 {
        let mut input = obs.to_vec();
        input.extend_from_slice(act);
        let (a, b) = &mut self.scratch;
        let mut out = [0.0];
        self.critic
            .forward_one(&self.critic_theta, &input, &mut out, a, b);
        out[0]
    }

    /// Fills the critic's input rows [o, a(o)] for the batch's o (`next`: o') with the actor
    /// (`target`: its target copy), leaving the actor's pre-tanh outputs in its workspace.
    fn critic_input_of_actor(&mut self, target: bool, next: bool, rows: usize) {
        let (d_obs, du) = (self.actor.n_inputs(), self.max_action.len());
        let obs = if next {
            &self.batch_next
        } else {
            &self.batch_obs
        };
        self.actor_ws
            .input_mut(rows)
            .copy_from_slice(&obs[..rows * d_obs]);
        let theta = if target {
            &self.actor_target
        } else {
            &self.actor_theta
        };
        self.actor.forward(theta, &mut self.actor_ws, rows);
        let mu = &mut self.mu;
        mu.copy_from_slice(self.actor_ws.output(rows));
        let input = self.critic_ws.input_mut(rows);
        for r in 0..rows {
            let row = &mut input[r * (d_obs + du)..(r + 1) * (d_obs + du)];
            row[..d_obs].copy_from_slice(&obs[r * d_obs..(r + 1) * d_obs]);
            for j in 0..du {
                row[d_obs + j] = self.max_action[j] * mu[r * du + j].tanh();
            }
        }
    }

    /// One critic step and one actor step on a minibatch drawn from `buffer`; returns the
    /// critic's loss before its step.
    pub fn update(&mut self, buffer: &ReplayBuffer, rng: &mut Rng) -> f64 {
        let (b, d_obs, du) = (self.batch, buffer.d_obs, buffer.d_act);
        for (k, p) in self.picks.iter_mut().enumerate() {
            let i = rng.below(buffer.len());
            *p = i;
            self.batch_obs[k * d_obs..(k + 1) * d_obs]
                .copy_from_slice(&buffer.obs[i * d_obs..(i + 1) * d_obs]);
            self.batch_act[k * du..(k + 1) * du].copy_from_slice(&buffer.act[i * du..(i + 1) * du]);
            self.batch_next[k * d_obs..(k + 1) * d_obs]
                .copy_from_slice(&buffer.next_obs[i * d_obs..(i + 1) * d_obs]);
        }
        // y = r + γ Q'(o', a'(o')).
        self.critic_input_of_actor(true, true, b);
        self.critic
            .forward(&self.critic_target, &mut self.critic_ws, b);
        for (k, (&i, q)) in self.picks.iter().zip(self.critic_ws.output(b)).enumerate() {
            self.targets[k] = buffer.reward[i] + self.gamma * q;
        }
        // Critic: ½ mean (Q(o, a) − y)².
        let input = self.critic_ws.input_mut(b);
        for r in 0..b {
            let row = &mut input[r * (d_obs + du)..(r + 1) * (d_obs + du)];
            row[..d_obs].copy_from_slice(&self.batch_obs[r * d_obs..(r + 1) * d_obs]);
            row[d_obs..].copy_from_slice(&self.batch_act[r * du..(r + 1) * du]);
        }
        self.critic
            .forward(&self.critic_theta, &mut self.critic_ws, b);
        let mut loss = 0.0;
        {
            let (q, g) = self.critic_ws.output_and_grad_mut(b);
            for r in 0..b {
                let e = q[r] - self.targets[r];
                loss += 0.5 * e * e / b as f64;
                g[r] = e / b as f64;
            }
        }
        self.critic.backward(
            &self.critic_theta,
            &mut self.critic_ws,
            b,
            &mut self.grad_critic,
        );
        self.critic_adam
            .update(&mut self.critic_theta, &self.grad_critic);
        // Actor: −mean Q(o, a(o)), through ∂Q/∂a and a = a_max tanh(μ).
        self.critic_input_of_actor(false, false, b);
        self.critic
            .forward(&self.critic_theta, &mut self.critic_ws, b);
        self.critic_ws.output_grad_mut(b).fill(-1.0 / b as f64);
        self.critic.input_gradient(
            &self.critic_theta,
            &mut self.critic_ws,
            b,
            &mut self.input_grad,
        );
        {
            let (mu, g) = self.actor_ws.output_and_grad_mut(b);
            for r in 0..b {
                for j in 0..du {
                    let t = mu[r * du + j].tanh();
                    g[r * du + j] = self.input_grad[r * (d_obs + du) + d_obs + j]
                        * self.max_action[j]
                        * (1.0 - t * t);
                }
            }
        }
        self.actor.backward(
            &self.actor_theta,
            &mut self.actor_ws,
            b,
            &mut self.grad_actor,
        );
        self.actor_adam
            .update(&mut self.actor_theta, &self.grad_actor);
        // Targets: θ' ← τ θ + (1 − τ) θ'.
        for (t, s) in [
            (&mut self.actor_target, &self.actor_theta),
            (&mut self.critic_target, &self.critic_theta),
        ] {
            for (t, s) in t.iter_mut().zip(s) {
                *t += self.tau * (s - *t);
            }
        }
        loss
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config() -> DdpgConfig {
        DdpgConfig {
            actor_hidden: vec![16, 16],
            critic_hidden: vec![16, 16],
            learning_rate: 1e-3,
            gamma: 0.98,
            tau: 0.005,
            batch_size: 32,
            buffer_size: 1000,
            learning_starts: 100,
            noise_std: 0.1,
            episode_steps: 200,
            steps_per_task: 1000,
            starts: Starts::Random,
            eval_episodes: 5,
            seed: 1,
        }
    }

    #[test]
    fn the_ring_keeps_the_newest_transitions() {
        let mut b = ReplayBuffer::new(1, 1, 3);
        for i in 0..5 {
            let v = i as f64;
            b.push(&[v], &[v], v, &[v + 1.0]);
        }
        assert_eq!(b.len(), 3);
        let mut kept = b.reward.clone();
        kept.sort_by(f64::total_cmp);
        assert_eq!(kept, [2.0, 3.0, 4.0]);
    }

    /// The critic step fits Q to the targets: on a fixed buffer with a constant reward r and
    /// γ-discounting, Q tends to r / (1 − γ) everywhere, the fixed point of its update.
    #[test]
    fn the_critic_learns_the_value_of_a_constant_reward() {
        let mut c = config();
        c.gamma = 0.5;
        c.tau = 0.05;
        let mut rng = Rng::new(3);
        let mut agent = Ddpg::new(2, &[2.0], &c, &mut rng).unwrap();
        let mut buffer = ReplayBuffer::new(2, 1, 200);
        for _ in 0..200 {
            let o = [rng.uniform_in(-1.0, 1.0), rng.uniform_in(-1.0, 1.0)];
            let n = [rng.uniform_in(-1.0, 1.0), rng.uniform_in(-1.0, 1.0)];
            buffer.push(&o, &[rng.uniform_in(-2.0, 2.0)], 1.0, &n);
        }
        for _ in 0..3000 {
            agent.update(&buffer, &mut rng);
        }
        for _ in 0..5 {
            let o = [rng.uniform_in(-1.0, 1.0), rng.uniform_in(-1.0, 1.0)];
            let q = agent.q(&o, &[rng.uniform_in(-2.0, 2.0)]);
            assert!((q - 2.0).abs() < 0.15, "Q = {q}, expected r / (1 − γ) = 2");
        }
    }

    /// The actor step climbs the critic: with the reward −(a − 1)² and γ → 0 the critic learns
    /// Q(o, a) = −(a − 1)², and the actor's actions move to its best action a = 1 (a wrong sign
    /// or a missing tanh factor would drive them to a limit, ±2).
    #[test]
    fn the_actor_finds_the_critics_best_action() {
        let c = config();
        let mut rng = Rng::new(5);
        let mut agent = Ddpg::new(2, &[2.0], &c, &mut rng).unwrap();
        let mut buffer = ReplayBuffer::new(2, 1, 500);
        for _ in 0..500 {
            let o = [rng.uniform_in(-1.0, 1.0), rng.uniform_in(-1.0, 1.0)];
            let a = rng.uniform_in(-2.0, 2.0);
            buffer.push(&o, &[a], -(a - 1.0) * (a - 1.0), &o);
        }
        agent.gamma = 1e-9;
        let obs: Vec<f64> = (0..40).map(|_| rng.uniform_in(-1.0, 1.0)).collect();
        let mut u = [0.0];
        agent.act(&obs[..2], &mut u);
        let start = u[0];
        for _ in 0..4000 {
            agent.update(&buffer, &mut rng);
        }
        for o in obs.chunks_exact(2) {
            agent.act(o, &mut u);
            assert!(
                (u[0] - 1.0).abs() < 0.2,
                "a(o) = {} (best 1; it started at {start})",
                u[0]
            );
        }
        // The critic agrees: Q at a = 1 beats Q at the limits.
        let q = |agent: &mut Ddpg, a: f64| agent.q(&obs[..2], &[a]);
        assert!(
            q(&mut agent, 1.0) > q(&mut agent, 2.0) && q(&mut agent, 1.0) > q(&mut agent, -2.0)
        );
    }

    #[test]
    fn bad_settings_are_named() {
        let mut c = config();
        c.gamma = 1.0;
        assert!(c.validate().unwrap_err().to_string().contains("gamma"));
        let mut c = config();
        c.buffer_size = 10;
        assert!(
            c.validate()
                .unwrap_err()
                .to_string()
                .contains("buffer_size")
        );
        let mut c = config();
        c.actor_hidden = vec![];
        assert!(
            c.validate()
                .unwrap_err()
                .to_string()
                .contains("actor_hidden")
        );
        assert!(config().validate().is_ok());
    }
}

/// A DDPG experiment file (`configs/pendulum-ddpg.toml`): the pendulum, the task order and the
/// agent. Every key is required; unknown keys are rejected.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DdpgExperiment {
    /// "pendulum" (the only environment the baseline runs on).
    pub environment: String,
    /// `[run]`.
    pub run: DdpgRun,
    /// `[env]`: the pendulum, as in `configs/pendulum.toml`.
    pub env: smtgps_sim::pendulum::PendulumParams,
    /// `[ddpg]`.
    pub ddpg: DdpgConfig,
}

/// `[run]` of a DDPG experiment.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DdpgRun {
    /// Names the run directory.
    pub name: String,
    /// Order of the task conditions (indices into env.conditions).
    pub task_order: Vec<usize>,
}

impl DdpgExperiment {
    /// Reads and checks `path`; the error names the file and the key.
    pub fn load(path: &std::path::Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let exp: DdpgExperiment =
            toml::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
        if exp.environment != "pendulum" {
            return Err(format!(
                "{}: environment = \"{}\": the DDPG baseline runs on \"pendulum\" only",
                path.display(),
                exp.environment
            ));
        }
        exp.env
            .validate()
            .map_err(|e| format!("{}: env.{e}", path.display()))?;
        exp.ddpg
            .validate()
            .map_err(|e| format!("{}: ddpg.{e}", path.display()))?;
        if let Some(&bad) = exp
            .run
            .task_order
            .iter()
            .find(|&&c| c >= exp.env.conditions.len())
        {
            return Err(format!(
                "{}: run.task_order names condition {bad}; env.conditions has {}",
                path.display(),
                exp.env.conditions.len()
            ));
        }
        Ok(exp)
    }
}

/// One training episode's return (Σ gymnasium rewards).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Episode {
    /// Task (0-based, in the order).
    pub task: usize,
    /// Episode within the run.
    pub episode: usize,
    /// Environment steps so far.
    pub steps: usize,
    /// Σ r.
    pub ret: f64,
}

/// The actor alone, noiseless, from one task's condition over the environment's horizon.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TaskEvaluation {
    /// After this task (0-based).
    pub after_task: usize,
    /// On this task.
    pub task: usize,
    /// Its condition index.
    pub condition: usize,
    /// |wrap θ_T|.
    pub final_error: f64,
    /// |wrap θ_T| < the success angle.
    pub success: bool,
    /// Gymnasium's cost over the horizon (Σ wrap(θ)² + 0.1 θ̇² + 0.001 u²).
    pub gymnasium_cost: f64,
}

/// The actor alone on gymnasium's protocol: random starts, `episode_steps` steps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RandomStartEvaluation {
    /// After this task (0-based).
    pub after_task: usize,
    /// Mean return.
    pub mean: f64,
    /// Its standard deviation over the episodes.
    pub std: f64,
}

/// Gymnasium's reward of taking `u` (clipped to `max`) in state `x`.
fn reward(x: &[f64], u: f64, max: f64) -> f64 {
    let th = smtgps_sim::pendulum::wrap_angle(x[0]);
    let u = u.clamp(-max, max);
    -(th * th + 0.1 * x[1] * x[1] + 0.001 * u * u)
}

/// Observation [cos θ, sin θ, θ̇] of state x.
fn observe(x: &[f64]) -> [f64; 3] {
    [x[0].cos(), x[0].sin(), x[1]]
}

/// Runs the actor alone (no exploration noise) for `steps` steps from `start`, handing each
/// step's reward to `on_reward`; the final state is left in `x`.
fn run_actor(
    env: &mut smtgps_sim::pendulum::Pendulum,
    agent: &mut Ddpg,
    start: &[f64],
    steps: usize,
    max: f64,
    x: &mut [f64; 2],
    mut on_reward: impl FnMut(f64),
) -> Result<(), String> {
    use smtgps_sim::env::Environment;
    let sim = |e: smtgps_sim::env::SimError| e.to_string();
    env.reset(start).map_err(sim)?;
    env.observe(x).map_err(sim)?;
    for _ in 0..steps {
        let mut u = [0.0];
        agent.act(&observe(x), &mut u);
        on_reward(reward(x, u[0], max));
        env.step(&u).map_err(sim)?;
        env.observe(x).map_err(sim)?;
    }
    Ok(())
}

/// Runs the experiment: the tasks in order, every transition replayed, the actor evaluated
/// after each task. `episode` and `task_done` report as it goes.
pub fn train(
    exp: &DdpgExperiment,
    mut episode: impl FnMut(&Episode),
    mut task_done: impl FnMut(&[TaskEvaluation], &RandomStartEvaluation),
) -> Result<(), String> {
    use smtgps_sim::env::Environment;
    let c = &exp.ddpg;
    let max = exp.env.max_torque;
    let mut rng = Rng::new(c.seed);
    let mut agent = Ddpg::new(3, &[max], c, &mut rng).map_err(|e| e.to_string())?;
    let mut env =
        smtgps_sim::pendulum::Pendulum::new(exp.env.clone()).map_err(|e| e.to_string())?;
    let conditions = exp.env.condition_vectors();
    let mut buffer = ReplayBuffer::new(3, 1, c.buffer_size);
    let sim = |e: smtgps_sim::env::SimError| e.to_string();
    let (mut steps, mut episodes) = (0usize, 0usize);
    let mut x = [0.0; 2];
    for (m, &cond) in exp.run.task_order.iter().enumerate() {
        let mut task_steps = 0;
        while task_steps < c.steps_per_task {
            let start = match c.starts {
                Starts::Conditions => conditions[cond].clone(),
                Starts::Random => vec![
                    rng.uniform_in(-std::f64::consts::PI, std::f64::consts::PI),
                    rng.uniform_in(-1.0, 1.0),
                ],
            };
            env.reset(&start).map_err(sim)?;
            env.observe(&mut x).map_err(sim)?;
            let mut ret = 0.0;
            for _ in 0..c.episode_steps {
                let o = observe(&x);
                let mut u = [0.0];
                if steps < c.learning_starts {
                    u[0] = rng.uniform_in(-max, max);
                } else {
                    agent.act(&o, &mut u);
                    u[0] = (u[0] + c.noise_std * max * rng.normal()).clamp(-max, max);
                }
                let r = reward(&x, u[0], max);
                env.step(&u).map_err(sim)?;
                env.observe(&mut x).map_err(sim)?;
                buffer.push(&o, &u, r, &observe(&x));
                ret += r;
                steps += 1;
                task_steps += 1;
                if steps >= c.learning_starts && buffer.len() >= c.batch_size {
                    agent.update(&buffer, &mut rng);
                }
            }
            episode(&Episode {
                task: m,
                episode: episodes,
                steps,
                ret,
            });
            episodes += 1;
        }
        // The actor alone on every task so far, and on gymnasium's random starts.
        let horizon = env.dims().horizon;
        let mut evals = Vec::new();
        for (j, &cj) in exp.run.task_order[..=m].iter().enumerate() {
            let mut cost = 0.0;
            run_actor(
                &mut env,
                &mut agent,
                &conditions[cj],
                horizon,
                max,
                &mut x,
                |r| cost -= r,
            )?;
            let err = smtgps_sim::pendulum::wrap_angle(x[0]).abs();
            evals.push(TaskEvaluation {
                after_task: m,
                task: j,
                condition: cj,
                final_error: err,
                success: env.is_success(&x),
                gymnasium_cost: cost,
            });
        }
        let mut eval_rng = Rng::new(c.seed ^ 0xE7A1_0000 ^ m as u64);
        let mut returns = Vec::new();
        for _ in 0..c.eval_episodes {
            let start = [
                eval_rng.uniform_in(-std::f64::consts::PI, std::f64::consts::PI),
                eval_rng.uniform_in(-1.0, 1.0),
            ];
            let mut ret = 0.0;
            run_actor(
                &mut env,
                &mut agent,
                &start,
                c.episode_steps,
                max,
                &mut x,
                |r| ret += r,
            )?;
            returns.push(ret);
        }
        let n = returns.len().max(1) as f64;
        let mean = returns.iter().sum::<f64>() / n;
        let std = (returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n).sqrt();
        task_done(
            &evals,
            &RandomStartEvaluation {
                after_task: m,
                mean,
                std,
            },
        );
    }
    Ok(())
}
