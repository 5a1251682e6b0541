//! The fixed-size messages: task assignment, rollout request, control, heartbeat.
//!
//! Each is `#[repr(C)]`, starts with a [`Stamp`] (schema version, kind, run epoch — filled in by
//! the [`Publisher`](super::Publisher)), and has a stable iceoryx2 type name, so a process of
//! another build with another layout cannot open the channel at all.

use iceoryx2::prelude::ZeroCopySend;

use super::channel::Channel;
use super::header::MessageKind;
use crate::wire_enum::wire_enum;

/// `RolloutRequest::sampler` for "any sampler may take it".
pub const ANY_SAMPLER: u32 = u32::MAX;

/// The first field of every fixed-size message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("smtgps::wire::Stamp")]
pub struct Stamp {
    /// [`SCHEMA_VERSION`](super::SCHEMA_VERSION) of the producer.
    pub schema_version: u32,
    /// [`MessageKind`] as u32.
    pub kind: u32,
    /// The run epoch of the producer.
    pub run_epoch: u64,
    /// When it was sent: the publisher's wall clock, ns since the Unix epoch (0: not stamped).
    pub sent_unix_ns: u64,
}

/// A fixed-size message of one channel.
pub trait FixedMessage: Copy + core::fmt::Debug + Default + ZeroCopySend + 'static {
    /// The channel it travels on.
    const CHANNEL: Channel;
    /// Its kind.
    const KIND: MessageKind;
    /// Its stamp.
    fn stamp(&self) -> &Stamp;
    /// Its stamp, to fill in.
    fn stamp_mut(&mut self) -> &mut Stamp;
}

macro_rules! fixed_message {
    ($ty:ty, $channel:expr, $kind:expr) => {
        impl FixedMessage for $ty {
            const CHANNEL: Channel = $channel;
            const KIND: MessageKind = $kind;
            fn stamp(&self) -> &Stamp {
                &self.stamp
            }
            fn stamp_mut(&mut self) -> &mut Stamp {
                &mut self.stamp
            }
        }
    };
}

/// Which task the run works on now (channel `task`; the latest one is kept in the history).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("smtgps::wire::TaskAssignment")]
pub struct TaskAssignment {
    /// Schema, kind, epoch.
    pub stamp: Stamp,
    /// Task index m (0-based, in arrival order).
    pub task: u32,
    /// The environment's condition index of the task.
    pub condition: u32,
    /// Rollouts per iteration N.
    pub samples_per_iteration: u32,
    /// At most K iterations for the task.
    pub max_iterations: u32,
    /// The run seed every rollout's stream is derived from.
    pub run_seed: u64,
    /// The run config's fingerprint (`Config::fingerprint`): a sampler joining from another
    /// host checks that its config file is the run's.
    pub config_fingerprint: u64,
}
fixed_message!(TaskAssignment, Channel::Task, MessageKind::Task);

wire_enum! {
    /// Which controller a rollout runs.
    pub enum ControllerKind {
        /// The task's local linear-Gaussian controller (channel `controller`).
        Local = 0 => "local",
        /// The global policy (channel `policy`).
        Global = 1 => "global",
    }
    /// The kind of a raw field, if it is one.
    fn from_u32;
    /// Its name in logs and recordings.
    fn name;
}

/// Run rollouts `sample_begin..sample_end` of (task, iteration) (channel `rollout-request`).
///
/// Requests are not assumed to arrive (docs/design.md §9): the supervisor re-sends what is not answered
/// in time, and samplers and consumers ignore duplicates by (task, iteration, sample).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("smtgps::wire::RolloutRequest")]
pub struct RolloutRequest {
    /// Schema, kind, epoch.
    pub stamp: Stamp,
    /// Task index m.
    pub task: u32,
    /// Iteration.
    pub iteration: u32,
    /// The condition to start from (the task's for training; a test condition for evaluation).
    pub condition: u32,
    /// First sample index.
    pub sample_begin: u32,
    /// One past the last sample index.
    pub sample_end: u32,
    /// [`ControllerKind`] as u32.
    pub controller: u32,
    /// The sampler instance that should run it, or [`ANY_SAMPLER`].
    pub sampler: u32,
    /// `FLAG_*` bits of [`header`](super::header) (noiseless, evaluation).
    pub flags: u32,
    /// The run config's fingerprint, as in [`TaskAssignment::config_fingerprint`]: requests
    /// keep coming (a lost one is sent again), so a sampler joining over a tunnel learns the
    /// run's epoch and checks its config from the first one it gets.
    pub config_fingerprint: u64,
}
fixed_message!(
    RolloutRequest,
    Channel::RolloutRequest,
    MessageKind::RolloutRequest
);

impl RolloutRequest {
    /// The controller to run (None: a value no [`ControllerKind`] has).
    pub fn controller_kind(&self) -> Option<ControllerKind> {
        ControllerKind::from_u32(self.controller)
    }

    /// Whether the request is for the global policy.
    pub fn is_global(&self) -> bool {
        self.controller_kind() == Some(ControllerKind::Global)
    }
}

wire_enum! {
    /// Phases of a run.
    pub enum Phase {
        /// Starting, nothing assigned.
        Idle = 0 => "idle",
        /// Sample / fit / optimise iterations of the current task.
        LocalOptimisation = 1 => "local-optimisation",
        /// Collecting the successful trajectories D_m.
        Collect = 2 => "collect",
        /// Training the global policy (EWC).
        PolicyTraining = 3 => "policy-training",
        /// Evaluating the global policy.
        Evaluation = 4 => "evaluation",
        /// Done.
        Finished = 5 => "finished",
        /// MDGPS (Algorithm 1): the first S-step, on every condition's samples labelled with its
        /// starting controller, before the first C-step linearises the policy.
        CatchUp = 6 => "catch-up",
    }
    /// The phase of a raw field, if it is one.
    fn from_u32;
    /// Its name in logs, status and recordings.
    fn name;
}

wire_enum! {
    /// What a [`Control`] message asks.
    pub enum ControlCommand {
        /// Enter `phase` for (task, iteration).
        SetPhase = 1 => "set-phase",
        /// Finish what is in hand, release every port and exit.
        Shutdown = 2 => "shutdown",
        /// The run restarts on a new epoch after a lost worker: a worker the supervisor spawned
        /// exits as at [`ControlCommand::Shutdown`] (it is spawned again); a sampler a user
        /// attached rejoins the new epoch.
        Restart = 3 => "restart",
    }
    /// The command of a raw field, if it is one.
    fn from_u32;
    /// Its name in logs and recordings.
    fn name;
}

/// Phase change or shutdown (channel `control`; the latest is kept in the history).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("smtgps::wire::Control")]
pub struct Control {
    /// Schema, kind, epoch.
    pub stamp: Stamp,
    /// [`ControlCommand`] as u32.
    pub command: u32,
    /// [`Phase`] as u32.
    pub phase: u32,
    /// Task index m.
    pub task: u32,
    /// Iteration.
    pub iteration: u32,
}
fixed_message!(Control, Channel::Control, MessageKind::Control);

impl Control {
    /// The command (None: a value no [`ControlCommand`] has).
    pub fn command(&self) -> Option<ControlCommand> {
        ControlCommand::from_u32(self.command)
    }

    /// The phase (None: a value no [`Phase`] has).
    pub fn phase(&self) -> Option<Phase> {
        Phase::from_u32(self.phase)
    }

    /// Whether this is a shutdown: the end of the run, or its restart on a new epoch.
    pub fn is_shutdown(&self) -> bool {
        matches!(
            self.command(),
            Some(ControlCommand::Shutdown | ControlCommand::Restart)
        )
    }

    /// Whether the run restarts on a new epoch (see [`ControlCommand::Restart`]).
    pub fn is_restart(&self) -> bool {
        self.command() == Some(ControlCommand::Restart)
    }

    /// Whether this sets the phase `phase`.
    pub fn sets_phase(&self, phase: Phase) -> bool {
        self.command() == Some(ControlCommand::SetPhase) && self.phase() == Some(phase)
    }
}

wire_enum! {
    /// The role of a process.
    pub enum Role {
        /// Anything else (tests, benchmarks, tools).
        Other = 0 => "other",
        /// The supervisor.
        Supervisor = 1 => "supervisor",
        /// A sampler.
        Sampler = 2 => "sampler",
        /// The dynamics fitter.
        DynamicsFitter = 3 => "dynamics-fitter",
        /// The iLQR optimiser.
        Ilqr = 4 => "ilqr",
        /// The EWC learner.
        EwcLearner = 5 => "ewc-learner",
        /// A recorder of channels.
        Tap = 6 => "tap",
    }
    /// The role of a raw field, if it is one.
    fn from_u32;
    /// The role's name, as used in node names and process names.
    fn name;
}

wire_enum! {
    /// What a process is doing, in a [`Heartbeat`].
    pub enum ProcessState {
        /// Starting up.
        Starting = 0 => "starting",
        /// Waiting for work.
        Idle = 1 => "idle",
        /// Working.
        Busy = 2 => "busy",
        /// Shutting down.
        Stopping = 3 => "stopping",
    }
    /// The state of a raw field, if it is one.
    fn from_u32;
    /// Its name in logs and recordings.
    fn name;
}

/// "I am alive" (channel `heartbeat`), sent periodically by every process.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("smtgps::wire::Heartbeat")]
pub struct Heartbeat {
    /// Schema, kind, epoch.
    pub stamp: Stamp,
    /// OS process id.
    pub pid: u32,
    /// [`Role`] as u32.
    pub role: u32,
    /// Instance of the role (sampler index; 0 otherwise).
    pub instance: u32,
    /// [`ProcessState`] as u32.
    pub state: u32,
    /// Increments with every heartbeat of the process.
    pub seq: u64,
    /// While Busy on a stage: its [`Phase`] as u32 ([`Phase::Idle`], 0, otherwise).
    pub busy_phase: u32,
    /// While Busy on a stage: its task index.
    pub busy_task: u32,
    /// While Busy on a stage: its iteration.
    pub busy_iteration: u32,
    /// Where the sender runs: [`domain::place`](super::domain::place), a fingerprint of its host
    /// name and iceoryx2 domain. A heartbeat of another place than the supervisor's is from a
    /// remote process (over a tunnel), whose pid means nothing here.
    pub place: u32,
}
fixed_message!(Heartbeat, Channel::Heartbeat, MessageKind::Heartbeat);

impl Heartbeat {
    /// The sender's role (None: a value no [`Role`] has).
    pub fn sender_role(&self) -> Option<Role> {
        Role::from_u32(self.role)
    }

    /// The sender's state (None: a value no [`ProcessState`] has).
    pub fn sender_state(&self) -> Option<ProcessState> {
        ProcessState::from_u32(self.state)
    }

    /// The stage (phase, task, iteration) the sender is busy on, if it is busy on one.
    pub fn busy_on(&self) -> Option<(Phase, u32, u32)> {
        match (self.sender_state(), Phase::from_u32(self.busy_phase)) {
            (Some(ProcessState::Busy), Some(p)) if p != Phase::Idle => {
                Some((p, self.busy_task, self.busy_iteration))
            }
            _ => None,
        }
    }

    /// Whether it comes from instance `instance` of `role`.
    pub fn is_from(&self, role: Role, instance: u32) -> bool {
        self.sender_role() == Some(role) && self.instance == instance
    }
}
