//! What every smtgps process shares (docs/design.md §2): the worker command line
//! ([`WorkerArgs`]) and `main` ([`worker_main`]), the error type ([`ProcessError`]), heartbeats
//! ([`Heartbeats`]), the worker runtime ([`run_worker`] and its [`Handler`]) over a worker's
//! inboxes on one WaitSet ([`Waiter`], [`drain`], [`log_rejection`]), the per-iteration sample
//! buffer of the consumers ([`IterationBatch`]), and rollouts written in place into a loaned
//! trajectory ([`rollout`]).

/// The commit this build was made from (`git rev-parse HEAD` of the checkout, "unknown"
/// outside one): the provenance the experiments and the exported policy record.
pub const COMMIT: &str = env!("SMTGPS_COMMIT");

pub mod batch;
pub mod cli_check;
pub mod entry;
pub mod error;
pub mod inbox;
pub mod jobs;
pub mod rollout;
pub mod runtime;
pub mod worker;

pub use batch::IterationBatch;
pub use entry::worker_main;
pub use error::ProcessError;
pub use inbox::{Flow, Inbox, RunHeard, Waiter, drain, log_rejection};
pub use runtime::{Handler, Input, Runtime, Source, Stopped, run_worker};
pub use worker::{
    ComputeClock, Heartbeats, PHASE_EVALUATION, PHASE_LOCAL, PHASE_OPTIMIZER, PHASE_RELABEL,
    PHASE_SEARCH, PHASE_STEP_SELECTION, ParentWatch, WorkerArgs, append_task_steps, install_ctrlc,
    is_shutdown, load_config, process_alive, quiet_iceoryx, say, shape_of, shutdown_signal,
    wait_any, worker_node, write_steps,
};

/// (task, iteration) as one ordered key.
pub type StageId = (u32, u32);

/// `Control` phase-change targets read from a message: (phase, task, iteration).
pub fn control_target(c: &smtgps_wire::Control) -> StageId {
    (c.task, c.iteration)
}
