//! The sequential learner of eq. 6: trains θ task after task with Adam on minibatches of the
//! task's points, then stores the task's anchor (θ_i, F_i, λ_i) for the EWC term of later tasks.

use serde::{Deserialize, Serialize};

use crate::model::features::Features;
use crate::policy::adam::{Adam, AdamParams};
use crate::policy::data::TaskData;
use crate::policy::error::{PolicyError, check_dimensions};
use std::borrow::Cow;

use crate::policy::ewc::{Consolidation, EwcAnchor, Importance, ewc_penalty, online_anchor};
use crate::policy::fisher::fisher_diagonal;
use crate::policy::global::GlobalPolicy;
use crate::policy::gpm::{ProjectionMemory, Scratch};
use crate::policy::loss::{LossTerms, Objective, data_term, weight_decay_term};
use crate::policy::mas::mas_importance;
use crate::policy::mlp::{Activation, MlpLayout, Workspace};
use crate::policy::normalize::Normalization;
use crate::policy::si::PathIntegral;
use crate::rng::{Rng, mix_seed};

/// Which method: SMT-GPS (EWC anchors weighted by λ_i), the Policy1 baseline (every λ_i = 0:
/// plain fine-tuning; the Fisher is still computed and stored, for Fig. 5), or the MDGPS
/// baseline (Algorithm 1: every condition at once, `smtgps run` drives `shared::mdgps`; it
/// leaves no anchors).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// λ_i from the config.
    Smtgps = 0,
    /// λ_i = 0 for every task.
    Policy1 = 1,
    /// Algorithm 1 (λ_i = 0 should an anchor be set).
    Mdgps = 2,
}

impl Mode {
    /// Its name in a config (`[policy] mode`).
    pub fn name(self) -> &'static str {
        match self {
            Mode::Smtgps => "smtgps",
            Mode::Policy1 => "policy1",
            Mode::Mdgps => "mdgps",
        }
    }

    /// The method's name in prose.
    pub fn label(self) -> &'static str {
        match self {
            Mode::Smtgps => "SMT-GPS",
            Mode::Policy1 => "Policy1",
            Mode::Mdgps => "MDGPS",
        }
    }

    /// Its byte in a learner's state file.
    pub fn code(self) -> u8 {
        self as u8
    }

    /// The mode of a state file's byte, if it is one.
    pub fn from_code(code: u8) -> Option<Self> {
        [Mode::Smtgps, Mode::Policy1, Mode::Mdgps]
            .into_iter()
            .find(|m| m.code() == code)
    }

    /// Whether a task's S-step leaves its EWC anchor with λ from the config (else λ = 0).
    pub fn keeps_anchors(self) -> bool {
        self == Mode::Smtgps
    }
}

/// The learner's settings (docs/design.md §6 defaults), which are also the config's `[policy]`
/// section: a key left out takes its value from [`Default`], an unknown key is rejected.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyConfig {
    /// Hidden layer widths ([100, 100]); the input is dO and the output dU.
    pub hidden: Vec<usize>,
    /// The hidden layers' activation (ReLU, the paper's).
    pub activation: Activation,
    /// Standard deviation of the initial weights (0.01); biases start at 0.
    pub init_std: f64,
    /// Weight decay coefficient wd of wd · ½‖θ‖² (5e-3), biases included.
    pub weight_decay: f64,
    /// Adam learning rate (1e-3).
    pub lr: f64,
    /// The learning rate anneals over each training call (cosine) from `lr` to
    /// `lr_final_fraction · lr`, so that the last steps settle instead of jittering around the
    /// minimum (1: constant, the paper's form).
    pub lr_final_fraction: f64,
    /// Adam β1 (0.9).
    pub beta1: f64,
    /// Adam β2 (0.999).
    pub beta2: f64,
    /// Adam ε (1e-8).
    pub eps: f64,
    /// Minibatch size (25); a task with fewer points uses all of them.
    pub batch_size: usize,
    /// Adam steps of [`PolicyLearner::train_task`] (4000).
    pub steps_per_task: usize,
    /// SMT-GPS or Policy1.
    pub mode: Mode,
    /// λ_i of every task without an entry in `task_lambdas` (1.0: uniform).
    pub ewc_lambda: f64,
    /// λ_i per task index (0-based), overriding `ewc_lambda`; empty for uniform.
    pub task_lambdas: Vec<f64>,
    /// Seed of the initial weights and of the minibatch shuffles.
    pub seed: u64,
    /// The network's input features φ(x) of the state (`observation` in the config).
    #[serde(rename = "observation")]
    pub features: Features,
    /// Fixed input scales (one per feature, bias 0) instead of a normalisation fitted on the
    /// first task's data; empty to fit. Fixed scales keep later tasks' states in range.
    pub input_scale: Vec<f64>,
    /// With fixed scales, the point each input is centred on: the network sees
    /// (φ − offset) ⊙ scale (empty: 0).
    pub input_offset: Vec<f64>,
    /// The EWC floor φ_m of each new anchor, as a fraction of its largest Fisher entry
    /// (0: the paper's plain diagonal form).
    pub fisher_floor: f64,
    /// Rounds of relabelled policy rollouts after training on D_m (0: none, the paper's S-step).
    pub relabel_rounds: usize,
    /// Noisy policy rollouts per relabelling round (besides the noiseless one).
    pub relabel_rollouts: usize,
    /// Multiplier of the policy's noise in those rollouts.
    pub relabel_noise: f64,
    /// Adam steps after each relabelling round.
    pub relabel_steps: usize,
    /// Which step of the local controller labels a visited state (`clock` or `nearest`).
    pub relabel_time: crate::policy::RelabelTime,
    /// The radius of the relabelling's trust region, in the policy's normalised inputs (0: keep
    /// every visited state). A visited state is relabelled only if it lies within this distance
    /// of the local controller's own noiseless path at the step that labels it: the
    /// linear-Gaussian controller's action K_t x + k_t is the optimiser's feedback only near the
    /// states it was fitted on, and far from them it is a linear extrapolation that can point
    /// anywhere (a policy that falls early gets labels for the controller's late, upright
    /// states).
    pub relabel_radius: f64,
    /// β of the functional anchor (Learning without Forgetting, Li & Hoiem; 0: none, the
    /// paper's form). While task m trains, each of its points o also pulls the network towards
    /// the previous network's action there: the data term becomes
    /// ½ (u* − μθ(o))ᵀ P (u* − μθ(o)) + (β/2) (μ_prev(o) − μθ(o))ᵀ P (μ_prev(o) − μθ(o)),
    /// μ_prev the network θ_{m−1} left by the task before (its anchor's θ). Only the current
    /// task's points are used. Under Policy1 and MDGPS it is 0 whatever the config says.
    pub lwf_lambda: f64,
    /// What each anchor's per-parameter weight measures: `fisher` (diag F at θ_i on D_i, the
    /// paper's EWC) or `mas` (Memory Aware Synapses: the mean |∂‖μθ‖²/∂θ| on D_i).
    pub importance: Importance,
    /// How the anchors make the penalty: `separate` (one term per earlier task, eq. 6) or
    /// `online` (online EWC: one term at the last task's θ with the decayed sum of the
    /// importances, [`crate::policy::ewc::online_anchor`]).
    pub consolidation: Consolidation,
    /// γ of online EWC, the decay of the earlier importances at each new task (1: none).
    pub online_gamma: f64,
    /// ξ of Synaptic Intelligence, added to each parameter's squared movement over the task
    /// before it divides the path integral ([`crate::policy::si`]).
    pub si_damping: f64,
    /// The share of each earlier task's layer-input energy that Gradient Projection Memory
    /// keeps every later update off ([`crate::policy::gpm`]; 0: none, the paper's form). Under
    /// Policy1 and MDGPS no memory is kept whatever the config says.
    pub gpm_threshold: f64,
    /// The lowest layer whose updates Gradient Projection Memory projects (1: every hidden
    /// and output layer, the first layer left to the EWC term; 0: every layer). The first
    /// layer reads the few raw features, which one task's states already span, so projecting
    /// it leaves no room for the next task.
    pub gpm_from_layer: usize,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        let adam = AdamParams::default();
        Self {
            hidden: vec![100, 100],
            activation: Activation::Relu,
            init_std: 0.01,
            weight_decay: 5e-3,
            lr: adam.lr,
            lr_final_fraction: 1.0,
            beta1: adam.beta1,
            beta2: adam.beta2,
            eps: adam.eps,
            batch_size: 25,
            steps_per_task: 4000,
            mode: Mode::Smtgps,
            ewc_lambda: 1.0,
            task_lambdas: Vec::new(),
            seed: 0,
            features: Features::State,
            input_scale: Vec::new(),
            input_offset: Vec::new(),
            fisher_floor: 0.0,
            relabel_rounds: 0,
            relabel_rollouts: 30,
            relabel_noise: 10.0,
            relabel_steps: 1000,
            relabel_time: crate::policy::RelabelTime::Clock,
            lwf_lambda: 0.0,
            relabel_radius: 0.0,
            importance: Importance::Fisher,
            consolidation: Consolidation::Separate,
            online_gamma: 1.0,
            si_damping: 1e-3,
            gpm_threshold: 0.0,
            gpm_from_layer: 1,
        }
    }
}

impl PolicyConfig {
    /// Checks every value's range.
    pub fn validate(&self) -> Result<(), PolicyError> {
        let bad = |field: &'static str, reason: String| Err(PolicyError::Config { field, reason });
        if self.hidden.contains(&0) {
            return bad("hidden", format!("{:?} has a zero width", self.hidden));
        }
        let non_negative = |fields: &[(&'static str, f64)]| match fields
            .iter()
            .find(|(_, v)| !(v.is_finite() && *v >= 0.0))
        {
            Some(&(field, v)) => bad(field, format!("= {v}, expected finite and ≥ 0")),
            None => Ok(()),
        };
        non_negative(&[
            ("init_std", self.init_std),
            ("weight_decay", self.weight_decay),
        ])?;
        for (field, v) in [("lr", self.lr), ("eps", self.eps)] {
            if !(v.is_finite() && v > 0.0) {
                return bad(field, format!("= {v}, expected finite and > 0"));
            }
        }
        for (field, v) in [("beta1", self.beta1), ("beta2", self.beta2)] {
            if !(0.0..1.0).contains(&v) {
                return bad(field, format!("= {v}, expected in [0, 1)"));
            }
        }
        if !(self.lr_final_fraction > 0.0 && self.lr_final_fraction <= 1.0) {
            return bad(
                "lr_final_fraction",
                format!("= {}, expected in (0, 1]", self.lr_final_fraction),
            );
        }
        if self.batch_size == 0 {
            return bad("batch_size", "= 0, expected ≥ 1".into());
        }
        non_negative(&[
            ("relabel_noise", self.relabel_noise),
            ("relabel_radius", self.relabel_radius),
            ("lwf_lambda", self.lwf_lambda),
            ("fisher_floor", self.fisher_floor),
        ])?;
        if !(self.gpm_threshold.is_finite() && (0.0..=1.0).contains(&self.gpm_threshold)) {
            return Err(PolicyError::Config {
                field: "gpm_threshold",
                reason: format!("= {}, expected in [0, 1]", self.gpm_threshold),
            });
        }
        if self.gpm_from_layer > self.hidden.len() {
            return Err(PolicyError::Config {
                field: "gpm_from_layer",
                reason: format!(
                    "= {}, the network has layers 0 ..= {} (one per hidden width and the output)",
                    self.gpm_from_layer,
                    self.hidden.len()
                ),
            });
        }
        if !(self.si_damping.is_finite() && self.si_damping > 0.0) {
            return bad(
                "si_damping",
                format!("= {}, expected finite and > 0", self.si_damping),
            );
        }
        if let Some(v) = self
            .input_scale
            .iter()
            .find(|v| !(v.is_finite() && **v > 0.0))
        {
            return bad(
                "input_scale",
                format!("has {v}, expected finite values > 0"),
            );
        }
        if !self.input_offset.is_empty() && self.input_offset.len() != self.input_scale.len() {
            return bad(
                "input_offset",
                format!(
                    "has {} entries, expected one per input_scale entry ({})",
                    self.input_offset.len(),
                    self.input_scale.len()
                ),
            );
        }
        if let Some(v) = self.input_offset.iter().find(|v| !v.is_finite()) {
            return bad("input_offset", format!("has {v}, expected finite values"));
        }
        if !(self.online_gamma > 0.0 && self.online_gamma <= 1.0) {
            return bad(
                "online_gamma",
                format!("= {}, expected in (0, 1]", self.online_gamma),
            );
        }
        for v in std::iter::once(&self.ewc_lambda).chain(&self.task_lambdas) {
            if !(v.is_finite() && *v >= 0.0) {
                return bad("ewc_lambda", format!("value {v}, expected finite and ≥ 0"));
            }
        }
        Ok(())
    }

    /// The relabelling settings.
    pub fn relabel(&self) -> crate::policy::Relabel {
        crate::policy::Relabel {
            time: self.relabel_time,
            rounds: self.relabel_rounds,
            rollouts: self.relabel_rollouts,
            noise_scale: self.relabel_noise,
            steps: self.relabel_steps,
            radius: self.relabel_radius,
        }
    }

    /// Adam's hyperparameters from this config.
    pub fn adam(&self) -> AdamParams {
        AdamParams {
            lr: self.lr,
            beta1: self.beta1,
            beta2: self.beta2,
            eps: self.eps,
        }
    }
}

/// What one training call did.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainReport {
    /// Adam steps taken.
    pub steps: usize,
    /// The minibatch loss (total) at every step, before that step's update.
    pub losses: Vec<f64>,
    /// The parts of the last step's minibatch loss.
    pub last: LossTerms,
}

/// What [`PolicyLearner::train_task`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskReport {
    /// The task's index (0-based) = its anchor's index.
    pub task: usize,
    /// The training call.
    pub train: TrainReport,
    /// The loss over all of the task's points after training.
    pub loss: LossTerms,
    /// λ_i stored with the task's anchor.
    pub lambda: f64,
}

/// The global policy's learner: θ, the fixed observation normalisation, the anchors of the tasks
/// trained so far, Adam's state and the policy variance.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyLearner {
    pub(crate) config: PolicyConfig,
    pub(crate) layout: MlpLayout,
    pub(crate) theta: Vec<f64>,
    pub(crate) normalization: Option<Normalization>,
    pub(crate) anchors: Vec<EwcAnchor>,
    pub(crate) adam: Adam,
    pub(crate) policy_variance: Vec<f64>,
    /// dX of the states the features are computed from.
    pub(crate) d_state: usize,
    /// Synaptic Intelligence's path integral since the last anchor (importance `si` only).
    pub(crate) path: Option<PathIntegral>,
    /// Gradient Projection Memory's bases (`gpm_threshold` > 0 only).
    pub(crate) memory: Option<ProjectionMemory>,
}

impl PolicyLearner {
    /// A fresh learner for observations of `d_obs` and actions of `du` dimensions: layer sizes
    /// [d_obs, hidden…, du], weights N(0, init_std²) from `Rng::new(seed)`, biases 0, no
    /// normalisation yet (fitted by the first training call), policy variance 1.
    pub fn new(d_obs: usize, du: usize, config: PolicyConfig) -> Result<Self, PolicyError> {
        config.validate()?;
        let d_in = config.features.dim(d_obs);
        if !config.input_scale.is_empty() && config.input_scale.len() != d_in {
            return Err(PolicyError::Config {
                field: "input_scale",
                reason: format!(
                    "has {} entries, expected one per network input ({d_in})",
                    config.input_scale.len()
                ),
            });
        }
        let mut sizes = vec![d_in];
        sizes.extend_from_slice(&config.hidden);
        sizes.push(du);
        let layout = MlpLayout::with_activation(&sizes, config.activation)?;
        let theta = layout.init(&mut Rng::new(config.seed), config.init_std);
        let adam = Adam::new(config.adam(), layout.n_params());
        let path = (config.importance == Importance::Si).then(|| PathIntegral::starting_at(&theta));
        let memory = (config.gpm_threshold > 0.0).then(|| ProjectionMemory::empty(&layout));
        Ok(Self {
            config,
            path,
            memory,
            theta,
            normalization: None,
            anchors: Vec::new(),
            adam,
            policy_variance: vec![1.0; du],
            layout,
            d_state: d_obs,
        })
    }

    /// Gradient Projection Memory's basis size per layer (empty without a memory).
    pub fn memory_ranks(&self) -> Vec<usize> {
        self.memory
            .as_ref()
            .map(ProjectionMemory::ranks)
            .unwrap_or_default()
    }

    /// The settings.
    pub fn config(&self) -> &PolicyConfig {
        &self.config
    }

    /// The network's layer sizes and parameter order.
    pub fn layout(&self) -> &MlpLayout {
        &self.layout
    }

    /// θ.
    pub fn theta(&self) -> &[f64] {
        &self.theta
    }

    /// Replaces θ (same length, finite).
    pub fn set_theta(&mut self, theta: &[f64]) -> Result<(), PolicyError> {
        self.check_param_len("theta", theta.len())?;
        crate::policy::error::check_finite("theta", theta, theta.len())?;
        self.theta.copy_from_slice(theta);
        if let Some(path) = &mut self.path {
            *path = PathIntegral::starting_at(theta);
        }
        Ok(())
    }

    /// The observation normalisation, once fitted.
    pub fn normalization(&self) -> Option<&Normalization> {
        self.normalization.as_ref()
    }

    /// Sets the normalisation (instead of fitting it on the first training call).
    pub fn set_normalization(&mut self, n: Normalization) -> Result<(), PolicyError> {
        let d = self.layout.n_inputs();
        if n.scale.len() != d || n.bias.len() != d {
            return Err(PolicyError::Dimension {
                what: "normalization length",
                expected: d,
                got: n.scale.len().max(n.bias.len()),
            });
        }
        crate::policy::error::check_finite("normalization.scale", &n.scale, d)?;
        crate::policy::error::check_finite("normalization.bias", &n.bias, d)?;
        self.normalization = Some(n);
        Ok(())
    }

    /// The anchors (θ_i, F_i, λ_i) of the tasks trained so far, in task order.
    pub fn anchors(&self) -> &[EwcAnchor] {
        &self.anchors
    }

    /// Appends an anchor (lengths must match θ; F ≥ 0; λ ≥ 0).
    pub fn push_anchor(&mut self, anchor: EwcAnchor) -> Result<(), PolicyError> {
        self.check_param_len("anchor theta", anchor.theta.len())?;
        self.check_param_len("anchor fisher", anchor.fisher.len())?;
        crate::policy::error::check_finite("anchor theta", &anchor.theta, anchor.theta.len())?;
        crate::policy::error::check_finite("anchor fisher", &anchor.fisher, anchor.fisher.len())?;
        if anchor.fisher.iter().any(|f| *f < 0.0)
            || !(anchor.lambda.is_finite() && anchor.lambda >= 0.0)
            || !(anchor.floor.is_finite() && anchor.floor >= 0.0)
        {
            return Err(PolicyError::Config {
                field: "anchor",
                reason: "Fisher entries, λ and the floor must be ≥ 0".into(),
            });
        }
        self.anchors.push(anchor);
        Ok(())
    }

    /// Adam's state.
    pub fn optimizer(&self) -> &Adam {
        &self.adam
    }

    /// The policy's action variance per dimension (diagonal covariance): 1 / mean P_kk over the
    /// points of the latest training call (1 before any training).
    pub fn policy_variance(&self) -> &[f64] {
        &self.policy_variance
    }

    /// SMT-GPS or Policy1.
    pub fn mode(&self) -> Mode {
        self.config.mode
    }

    /// λ_i the anchor of task `task` gets: 0 under Policy1, else `task_lambdas[task]` or
    /// `ewc_lambda`.
    pub fn lambda_for_task(&self, task: usize) -> f64 {
        if !self.config.mode.keeps_anchors() {
            return 0.0;
        }
        self.config
            .task_lambdas
            .get(task)
            .copied()
            .unwrap_or(self.config.ewc_lambda)
    }

    /// β of the functional anchor in the next training call: `lwf_lambda` under SMT-GPS once a
    /// task has left its network, else 0.
    pub fn lwf_weight(&self) -> f64 {
        if self.config.mode.keeps_anchors() && !self.anchors.is_empty() {
            self.config.lwf_lambda
        } else {
            0.0
        }
    }

    /// `data` with the functional anchor folded in (`None` when β = 0: the data as it is).
    /// Since ½ eᵀPe + (β/2) dᵀPd with e = u* − μ and d = μ_prev − μ equals
    /// ((1+β)/2) (ū − μ)ᵀ P (ū − μ) + a constant, for ū = (u* + β μ_prev)/(1 + β), training on
    /// targets ū with precisions (1 + β) P has the gradient of the sum of both terms.
    pub fn functional_data(&self, data: &TaskData) -> Result<Option<TaskData>, PolicyError> {
        self.check_data(data)?;
        let obs = self.normalized(data);
        Ok(self
            .functional_targets(data, &obs)
            .map(|(targets, precision)| TaskData {
                d_obs: data.d_obs,
                du: data.du,
                obs: data.obs.clone(),
                targets,
                precision,
            }))
    }

    /// The targets ū and precisions (1 + β) P of [`Self::functional_data`], from `data` and its
    /// normalised inputs `obs` (`None` when β = 0).
    fn functional_targets(&self, data: &TaskData, obs: &[f64]) -> Option<(Vec<f64>, Vec<f64>)> {
        let beta = self.lwf_weight();
        let previous = self.anchors.last().filter(|_| beta > 0.0)?;
        let (d_in, du, n) = (self.layout.n_inputs(), data.du, data.len());
        let chunk = n.clamp(1, 256);
        let mut ws = Workspace::new(&self.layout, chunk);
        let mut targets = Vec::with_capacity(n * du);
        for start in (0..n).step_by(chunk) {
            let rows = chunk.min(n - start);
            ws.input_mut(rows)
                .copy_from_slice(&obs[start * d_in..(start + rows) * d_in]);
            self.layout.forward(&previous.theta, &mut ws, rows);
            let mine = &data.targets[start * du..(start + rows) * du];
            targets.extend(
                mine.iter()
                    .zip(ws.output(rows))
                    .map(|(u, p)| (u + beta * p) / (1.0 + beta)),
            );
        }
        let precision = data.precision.iter().map(|p| (1.0 + beta) * p).collect();
        Some((targets, precision))
    }

    /// The global policy π_θ as it stands (a copy, for samplers); identity normalisation and
    /// variance 1 before the first training.
    pub fn policy(&self) -> GlobalPolicy {
        GlobalPolicy::from_parts(
            self.config.features,
            self.d_state,
            self.layout.clone(),
            self.theta.clone(),
            self.normalization
                .clone()
                .unwrap_or_else(|| Normalization::identity(self.layout.n_inputs())),
            self.policy_variance.clone(),
        )
    }

    /// Trains one task (Algorithm 2's S-step): fits the normalisation if this is the first
    /// training, runs `steps_per_task` Adam steps on `data` with the EWC term of every earlier
    /// anchor, sets the policy variance from `data`, then computes the Fisher at the trained θ
    /// and appends the anchor (θ_m, F_m, λ_m).
    pub fn train_task(&mut self, data: &TaskData) -> Result<TaskReport, PolicyError> {
        self.train_task_steps(data, self.config.steps_per_task)
    }

    /// [`Self::train_task`] with `steps` Adam steps instead of `steps_per_task`.
    pub fn train_task_steps(
        &mut self,
        data: &TaskData,
        steps: usize,
    ) -> Result<TaskReport, PolicyError> {
        let train = self.train(data, steps)?;
        let task = self.anchors.len();
        let lambda = self.lambda_for_task(task);
        let fisher = match self.config.importance {
            Importance::Fisher => self.fisher(data)?,
            Importance::Mas => self.mas(data)?,
            Importance::Si => self.path.as_ref().map_or_else(
                || vec![0.0; self.theta.len()],
                |p| p.importance(&self.theta, self.config.si_damping),
            ),
        };
        if let Some(path) = &mut self.path {
            *path = PathIntegral::starting_at(&self.theta);
        }
        if self.config.mode.keeps_anchors() && self.memory.is_some() {
            let inputs = self.normalized(data);
            let memory = self.memory.as_mut().ok_or(PolicyError::Empty {
                what: "projection memory",
            })?;
            memory.extend(
                &self.layout,
                &self.theta,
                &inputs,
                self.config.gpm_threshold,
                self.config.gpm_from_layer,
            )?;
        }
        let loss = self.loss(data, None)?;
        let floor = self.config.fisher_floor * fisher.iter().fold(0.0, |m: f64, f| m.max(*f));
        self.anchors.push(EwcAnchor {
            floor,
            theta: self.theta.clone(),
            fisher,
            lambda,
        });
        Ok(TaskReport {
            task,
            train,
            loss,
            lambda,
        })
    }

    /// The learning rate's factor at `step` of `steps`: ½(1 + cos(π step / steps)) from 1 down
    /// towards `lr_final_fraction`.
    fn lr_factor(&self, step: usize, steps: usize) -> f64 {
        let f = self.config.lr_final_fraction;
        let phase = step as f64 / steps.max(1) as f64;
        f + (1.0 - f) * 0.5 * (1.0 + (std::f64::consts::PI * phase).cos())
    }

    /// `steps` Adam steps on minibatches of `data` (loss of eq. 6 with the current anchors),
    /// without adding an anchor. Fits the normalisation if none is set; sets the policy variance
    /// from `data`. Minibatches walk a shuffle of the points (a fresh shuffle whenever fewer
    /// than a batch remain), drawn from a stream seeded by (seed, anchors so far, Adam step), so
    /// a saved and reloaded learner continues identically.
    ///
    /// A non-finite loss stops training with [`PolicyError::NonFiniteLoss`]; θ then holds the
    /// parameters before that step.
    pub fn train(&mut self, data: &TaskData, steps: usize) -> Result<TrainReport, PolicyError> {
        self.check_data(data)?;
        if self.normalization.is_none() {
            self.normalization = Some(if self.config.input_scale.is_empty() {
                let features = self.config.features.map_rows(&data.obs, data.d_obs);
                Normalization::fit(&features, self.layout.n_inputs())
            } else {
                let scale = self.config.input_scale.clone();
                let bias = match self.config.input_offset.as_slice() {
                    [] => vec![0.0; scale.len()],
                    offset => offset.iter().zip(&scale).map(|(o, s)| -o * s).collect(),
                };
                Normalization { scale, bias }
            });
        }
        self.policy_variance = data.policy_variance();
        let obs = self.normalized(data);
        let functional = self.functional_targets(data, &obs);
        let (data_targets, data_precision) = match &functional {
            Some((t, p)) => (t.as_slice(), p.as_slice()),
            None => (data.targets.as_slice(), data.precision.as_slice()),
        };
        let (d_in, du) = (self.layout.n_inputs(), data.du);
        let n = data.len();
        let batch = self.config.batch_size.min(n);
        let mut ws = Workspace::new(&self.layout, batch);
        let mut targets = vec![0.0; batch * du];
        let mut precision = vec![0.0; batch * du * du];
        let mut grad = vec![0.0; self.layout.n_params()];
        let mut order: Vec<usize> = (0..n).collect();
        let mut rng = shuffle_stream(self.config.seed, self.anchors.len(), self.adam.step);
        let anchors = penalty_anchors(&self.anchors, &self.config);
        // Synaptic Intelligence's record of each step: the data term's gradient and θ before
        // the update.
        let mut si_step = self
            .path
            .as_ref()
            .map(|_| (vec![0.0; grad.len()], vec![0.0; grad.len()]));
        // Gradient Projection Memory's projection of each update, once a task has left a basis.
        let memory = self
            .memory
            .as_ref()
            .filter(|m| m.ranks().iter().any(|&k| k > 0));
        let mut projected = memory.map(|_| (vec![0.0; grad.len()], Scratch::default()));
        let mut pos = n;
        let mut losses = Vec::with_capacity(steps);
        let mut last = LossTerms::default();
        for step in 0..steps {
            if pos + batch > n {
                shuffle(&mut order, &mut rng);
                pos = 0;
            }
            {
                let input = ws.input_mut(batch);
                for (r, &j) in order[pos..pos + batch].iter().enumerate() {
                    input[r * d_in..(r + 1) * d_in].copy_from_slice(&obs[j * d_in..(j + 1) * d_in]);
                    targets[r * du..(r + 1) * du]
                        .copy_from_slice(&data_targets[j * du..(j + 1) * du]);
                    precision[r * du * du..(r + 1) * du * du]
                        .copy_from_slice(&data_precision[j * du * du..(j + 1) * du * du]);
                }
            }
            pos += batch;
            self.layout.forward(&self.theta, &mut ws, batch);
            let data_loss = data_term(&mut ws, batch, du, &targets, &precision);
            self.layout.backward(&self.theta, &mut ws, batch, &mut grad);
            if let Some((g, before)) = &mut si_step {
                g.copy_from_slice(&grad);
                before.copy_from_slice(&self.theta);
            }
            last = LossTerms {
                data: data_loss,
                weight_decay: weight_decay_term(
                    &self.theta,
                    self.config.weight_decay,
                    Some(&mut grad),
                ),
                ewc: ewc_penalty(&self.theta, &anchors, Some(&mut grad)),
            };
            let total = last.total();
            if !total.is_finite() {
                return Err(PolicyError::NonFiniteLoss {
                    step,
                    global_step: self.adam.step + 1,
                    loss: total,
                });
            }
            losses.push(total);
            self.adam.params.lr = self.config.lr * self.lr_factor(step, steps);
            if let (Some(memory), Some((before, scratch))) = (memory, &mut projected) {
                // The gradient is projected before Adam sees it, or its moments would scale
                // the free directions' steps by the blocked ones' magnitude; the update is
                // projected after, since Adam's per-entry scaling turns it back into the span.
                memory.project(&self.layout, &mut grad, scratch);
                before.copy_from_slice(&self.theta);
                self.adam.update(&mut self.theta, &grad);
                for (t, b) in self.theta.iter_mut().zip(before.iter()) {
                    *t -= b;
                }
                memory.project(&self.layout, &mut self.theta, scratch);
                for (t, b) in self.theta.iter_mut().zip(before.iter()) {
                    *t += b;
                }
            } else {
                self.adam.update(&mut self.theta, &grad);
            }
            if let (Some(path), Some((g, before))) = (&mut self.path, &si_step) {
                path.record(g, before, &self.theta);
            }
        }
        self.adam.params.lr = self.config.lr;
        if let Some(index) = self.theta.iter().position(|t| !t.is_finite()) {
            return Err(PolicyError::NonFiniteParameters {
                step: steps.saturating_sub(1),
                index,
            });
        }
        Ok(TrainReport {
            steps,
            losses,
            last,
        })
    }

    /// The loss of eq. 6 over all of `data`'s points at the current θ (normalisation applied;
    /// identity before the first training), with the current anchors; its gradient into `grad`
    /// if given.
    pub fn loss(
        &self,
        data: &TaskData,
        grad: Option<&mut [f64]>,
    ) -> Result<LossTerms, PolicyError> {
        self.check_data(data)?;
        if let Some(g) = grad.as_deref() {
            self.check_param_len("gradient", g.len())?;
        }
        let obs = self.normalized(data);
        let anchors = self.penalty_anchors();
        let objective = Objective {
            layout: &self.layout,
            weight_decay: self.config.weight_decay,
            anchors: &anchors,
        };
        Ok(objective.evaluate(&self.theta, &obs, &data.targets, &data.precision, grad))
    }

    /// The anchors the penalty is taken over: the tasks' own (`separate`), or online EWC's one
    /// consolidated anchor (`online`).
    pub fn penalty_anchors(&self) -> Cow<'_, [EwcAnchor]> {
        penalty_anchors(&self.anchors, &self.config)
    }

    /// diag F at the current θ over `data`'s points (see [`fisher_diagonal`]).
    pub fn fisher(&self, data: &TaskData) -> Result<Vec<f64>, PolicyError> {
        self.check_data(data)?;
        let obs = self.normalized(data);
        Ok(fisher_diagonal(
            &self.layout,
            &self.theta,
            &obs,
            &data.precision,
        ))
    }

    /// The MAS importance Ω at the current θ over `data`'s points (see [`mas_importance`]).
    pub fn mas(&self, data: &TaskData) -> Result<Vec<f64>, PolicyError> {
        self.check_data(data)?;
        let obs = self.normalized(data);
        Ok(mas_importance(&self.layout, &self.theta, &obs))
    }

    /// `data`'s observations through the normalisation (identity if none is set yet).
    pub fn normalized(&self, data: &TaskData) -> Vec<f64> {
        let features = self.config.features.map_rows(&data.obs, data.d_obs);
        match &self.normalization {
            Some(n) => n.apply_rows(&features),
            None => features,
        }
    }

    fn check_data(&self, data: &TaskData) -> Result<(), PolicyError> {
        check_dimensions(&[
            (
                "task data dO (the state the features are computed from)",
                data.d_obs,
                self.d_state,
            ),
            (
                "task data dU (network output)",
                data.du,
                self.layout.n_outputs(),
            ),
        ])?;
        data.validate()
    }

    fn check_param_len(&self, what: &'static str, got: usize) -> Result<(), PolicyError> {
        check_dimensions(&[(what, got, self.layout.n_params())])
    }
}

/// [`PolicyLearner::penalty_anchors`] over the fields it reads (so that training can borrow
/// them beside the optimiser).
fn penalty_anchors<'a>(anchors: &'a [EwcAnchor], config: &PolicyConfig) -> Cow<'a, [EwcAnchor]> {
    match config.consolidation {
        Consolidation::Separate => Cow::Borrowed(anchors),
        Consolidation::Online => Cow::Owned(
            online_anchor(anchors, config.online_gamma)
                .into_iter()
                .collect(),
        ),
    }
}

/// The shuffle stream of a training call: seeded from the config seed, the number of anchors
/// and Adam's step count.
fn shuffle_stream(seed: u64, tasks: usize, step: u64) -> Rng {
    Rng::new(mix_seed(
        seed ^ 0x5348_5546_464c_4531, // "SHUFFLE1"
        &[tasks as u64, step],
        0x9E37_79B9_7F4A_7C15,
    ))
}

/// Fisher–Yates shuffle.
fn shuffle(order: &mut [usize], rng: &mut Rng) {
    for i in (1..order.len()).rev() {
        let j = rng.below(i + 1);
        order.swap(i, j);
    }
}
