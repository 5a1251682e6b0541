//! What a [`super::Method`] asks its driver for and what the driver tells it back: the one
//! vocabulary every method's outer loop speaks (docs/design.md §3, "The Method interface").
//!
//! A *unit* is what a method keeps one local controller for: a task under SMT-GPS and Policy1
//! (a position in `run.task_order`), a condition under MDGPS (the same positions, all at once).

use crate::local::task_loop::{IterationReport, SampleOutcome, Verdict};

/// What the driver does next.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Request {
    /// Unit `unit`'s local controller is the one its next samples use: the driver makes the
    /// unit's starting controller the first time, and (over processes) sends its assignment so
    /// that the workers take its condition.
    Begin { unit: usize },
    /// N rollouts of the unit's local controller at `iteration` (samples 0..N), and, with
    /// `noiseless`, its noiseless rollout as well.
    Sample {
        unit: usize,
        iteration: usize,
        noiseless: bool,
    },
    /// A dynamics fit on those samples and a C-step from it: the controller of `iteration` + 1,
    /// its KL bounded `against` the previous controller or the policy (with a fresh start if
    /// `fresh_start` names its attempt).
    Improve {
        unit: usize,
        iteration: usize,
        against: Against,
        fresh_start: Option<usize>,
    },
    /// An S-step (what it trains on: [`Train`]) at `iteration`.
    Train { what: Train, iteration: usize },
    /// The policy (last trained for `policy_of`: a task, or an iteration of every unit) alone,
    /// noiseless, on units 0..`units`; with `noisy`, also with its own noise
    /// (`[pipeline] noisy_evaluations` rollouts per unit, where the driver runs them).
    Evaluate {
        units: usize,
        policy_of: usize,
        noisy: bool,
    },
    /// A unit or an iteration is over ([`Close`]): the driver writes its results.
    Close(Close),
    /// The method is done.
    Finished,
}

/// What a C-step's KL bound is taken against.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Against {
    /// The unit's previous local controller (SMT-GPS's trust region).
    Previous,
    /// The global policy linearised at the unit's samples (MDGPS's mirror-descent step).
    Policy,
}

/// What an S-step trains on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Train {
    /// Task `task`'s D_m: the `collect_samples` more rollouts of the controller solved at the
    /// request's iteration (samples N..N + collect), then the S-step on the successful ones,
    /// with the task's anchor left after it. The driver may let the S-step run on beside the
    /// requests that follow; it must be finished by the next [`Request::Evaluate`] of this
    /// task's policy, and the previous task's by this one's start.
    Task(usize),
    /// Every unit's samples labelled with its starting controller (the first iteration of an
    /// untrained policy, so that the first linearisation is not of an untrained network).
    CatchUp,
    /// Every unit's samples labelled with its new controller (MDGPS's S-step).
    Joint,
}

/// What a [`Request::Close`] closes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Close {
    /// Task `unit` is over (its row of `results.csv`).
    Unit(usize),
    /// Iteration `iteration` of every unit is over (a row of `mdgps.csv`).
    Iteration(usize),
}

/// A request done, with what the method needs of its result.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Done<'a> {
    /// The [`Request::Begin`] is done.
    Begun,
    /// The samples' outcomes, and the noiseless rollout's if it was asked for.
    Sampled {
        outcomes: &'a [SampleOutcome],
        noiseless: Option<SampleOutcome>,
    },
    /// The C-step, with its KL (if bounded) and η, where the driver knows them.
    Improved { kl: Option<f64>, eta: f64 },
    /// The S-step is done or under way (see [`Train::Task`]).
    Trained,
    /// The policy was evaluated.
    Evaluated,
    /// The results of the [`Request::Close`] are out.
    Closed,
}

/// What feeding a result tells the driver.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fed {
    /// Nothing to report.
    Nothing,
    /// The samples were judged: what the unit's local loop does next.
    Judged(Verdict),
}

/// A unit's local loop as far as it ran: its iteration reports, and the iteration its
/// controller succeeded at.
#[derive(Debug, Clone, Copy)]
pub struct History<'a> {
    pub reports: &'a [IterationReport],
    pub solved_at: Option<usize>,
}

/// What the workers serving a method must do differently, read from the method instead of
/// its name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Serving {
    /// Every unit runs at once (MDGPS): the fitter keeps every unit's prior, a sampler holds
    /// the controller it received last, and the ilqr and learner take C-steps against the
    /// policy (the learner publishing its linearisation). Otherwise units come one after
    /// another and a new one replaces the ones before.
    pub all_at_once: bool,
    /// A task's S-step leaves its EWC anchor (θ_m, F_m, λ_m); without, λ is 0 for every task.
    pub anchors: bool,
    /// Tasks can be added while the job runs (`smtgps task add`).
    pub grows: bool,
    /// A stopped run can go on where it stopped (`--resume`, and a restart after a lost
    /// worker): from its last finished task, or for an all-at-once method from its last
    /// finished iteration, whose states the workers keep (`mdgps::state`).
    pub resumes: bool,
}

impl Serving {
    /// Units one after another, each task leaving its anchor, the order growing while the job
    /// runs, a stopped run going on from its last finished task (SMT-GPS).
    pub const SEQUENTIAL: Serving = Serving {
        all_at_once: false,
        anchors: true,
        grows: true,
        resumes: true,
    };
    /// Every unit at once from the start, no anchors, nothing added, a stopped run going on
    /// from its last finished iteration (MDGPS).
    pub const ALL_AT_ONCE: Serving = Serving {
        all_at_once: true,
        anchors: false,
        grows: false,
        resumes: true,
    };
}

/// A request the method did not make was answered.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{method}: {done} does not answer {request:?}")]
pub struct MethodError {
    pub method: &'static str,
    pub request: Request,
    pub done: &'static str,
}

impl Done<'_> {
    /// The result's name, for errors.
    pub fn name(&self) -> &'static str {
        match self {
            Done::Begun => "Begun",
            Done::Sampled { .. } => "Sampled",
            Done::Improved { .. } => "Improved",
            Done::Trained => "Trained",
            Done::Evaluated => "Evaluated",
            Done::Closed => "Closed",
        }
    }
}
