//! The errors of a process.

use thiserror::Error;

/// Anything that stops a process, naming what it was doing.
#[derive(Debug, Error)]
pub enum ProcessError {
    /// The config file could not be loaded.
    #[error(transparent)]
    Config(#[from] smtgps_shared::config::ConfigError),
    /// A channel failed.
    #[error("wire: {0}")]
    Wire(#[from] smtgps_wire::WireError),
    /// Building the environment or the initial controller failed.
    #[error(transparent)]
    Experiment(#[from] smtgps_shared::method::experiment::ExperimentError),
    /// The policy learner failed.
    #[error("policy: {0}")]
    Policy(#[from] smtgps_shared::policy::PolicyError),
    /// The dynamics fit failed.
    #[error("dynamics fit: {0}")]
    Dynamics(#[from] smtgps_shared::model::dynamics::DynamicsError),
    /// The LQR step failed.
    #[error("LQR: {0}")]
    Lqr(#[from] smtgps_shared::local::lqr::LqrError),
    /// A rollout failed.
    #[error(transparent)]
    Rollout(#[from] smtgps_shared::local::trajectory::RolloutError),
    /// A file could not be read or written.
    #[error("{path}: {source}{}", disk_fix(source))]
    Io {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// Ctrl-C could not be handled.
    #[error("installing the Ctrl-C handler: {0}")]
    Ctrlc(String),
    /// A command-line value is out of range or cannot apply to the config.
    #[error("{0}")]
    Usage(String),
    /// The worker binaries are not next to `smtgps`.
    #[error(
        "worker binaries missing: {}; they are built next to smtgps by `cargo build --release --workspace`",
        .0.join(", ")
    )]
    MissingBinaries(Vec<String>),
    /// A run of the same name is live on this host.
    #[error(
        "run '{run}' is already running on this host (live nodes: {}); stop it or choose another run name (--run)",
        .live.join(", ")
    )]
    AlreadyRunning {
        /// The run name.
        run: String,
        /// Its live nodes.
        live: Vec<String>,
    },
    /// Ctrl-C (or SIGTERM, SIGHUP: the signal is named).
    #[error("interrupted ({}){}", signal_name(), .0.as_deref().map(|d| format!(" while {d}")).unwrap_or_default())]
    Interrupted(Option<String>),
    /// A worker died or stopped answering, past what the run can absorb.
    #[error("{0}; the run stops")]
    WorkerLost(String),
    /// A worker reported that its stage failed (its own message says why).
    #[error("{0}")]
    StageFailed(String),
    /// A message asked for something the config does not have.
    #[error("{0}")]
    BadRequest(String),
    /// The event loop's waiting primitive failed.
    #[error("{0}")]
    Wait(String),
    /// A broken invariant of the process itself (a bug: please report it).
    #[error("internal error: {0}")]
    Internal(String),
}

/// A message's own error (a payload off its layout, an unusable run name) is a wire error.
impl From<smtgps_wire::MessageError> for ProcessError {
    fn from(e: smtgps_wire::MessageError) -> Self {
        ProcessError::Wire(e.into())
    }
}

impl ProcessError {
    /// An I/O error on `path`.
    pub fn io(path: impl std::fmt::Display, source: std::io::Error) -> Self {
        ProcessError::Io {
            path: path.to_string(),
            source,
        }
    }
}

/// What to do about a full or read-only disk, or a directory without write permission (empty
/// for other errors).
fn disk_fix(e: &std::io::Error) -> &'static str {
    const ENOSPC: i32 = 28;
    const EROFS: i32 = 30;
    const EDQUOT: i32 = 122;
    match e.raw_os_error() {
        Some(ENOSPC | EDQUOT) => {
            " (the disk is full: free space, then continue the run with `smtgps run … --resume`; \
             nothing half-written is kept)"
        }
        Some(EROFS) => {
            " (the file system is read-only: choose a writable run directory with --out, or \
             remount it writable and continue with `smtgps run … --resume`)"
        }
        _ if e.kind() == std::io::ErrorKind::PermissionDenied => {
            " (no permission to write there: choose a writable run directory with --out)"
        }
        _ => "",
    }
}

/// The name of the signal that asked for the shutdown ("Ctrl-C" for SIGINT or none).
fn signal_name() -> &'static str {
    match crate::shutdown_signal() {
        Some(15) => "SIGTERM",
        Some(1) => "SIGHUP",
        _ => "Ctrl-C",
    }
}
