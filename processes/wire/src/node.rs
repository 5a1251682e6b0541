//! The iceoryx2 node of a process, built the same way everywhere, and the clean-up of what
//! killed processes left behind.
//!
//! # Signals (Ctrl-C)
//!
//! Every node (and every [`waitset`]) is built with [`SignalHandlingMode::Disabled`]. In
//! iceoryx2 0.10 the only code that installs iceoryx2's own signal handler is the termination
//! check of `Node::wait` and `WaitSet::wait_*` under the default mode
//! (`HandleTerminationRequests`). That handler, once installed, captures SIGINT, SIGTERM,
//! SIGTSTP, SIGQUIT, SIGUSR1 and others into a flag only those calls read, replaces whatever
//! handler was there before (a `ctrlc` handler included) and does not chain to it: a loop that
//! does not poll `node.wait` then never sees Ctrl-C. With signal handling disabled, iceoryx2
//! never touches the signal dispositions, so:
//!
//! - a process that installs nothing dies on SIGINT/SIGTERM as usual (the next run's
//!   [`cleanup_dead_nodes`] removes what it left);
//! - a process that wants a clean shutdown installs `ctrlc` (before or after creating the node —
//!   the order does not matter) and checks its flag in its loop; every blocking wait of this
//!   module is bounded ([`SliceSubscriber::wait`](super::SliceSubscriber::wait)), so the loop
//!   comes round.
//!
//! Never call `Node::wait` or a `WaitSet` built with the default mode in an smtgps process: the
//! first such call would install iceoryx2's handler and silence Ctrl-C for the rest of the
//! process.

use core::time::Duration;

use iceoryx2::node::{NodeState, NodeView};
use iceoryx2::prelude::*;

use super::error::WireError;
use super::message::Role;
use super::run_name::RunName;

/// What [`cleanup_dead_nodes`] found and removed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CleanupReport {
    /// Nodes alive.
    pub alive: usize,
    /// Dead nodes whose resources were removed.
    pub cleaned: usize,
    /// Dead nodes whose resources could not be removed (permissions, another iceoryx2 version,
    /// or another process cleaning them at the same time).
    pub failed: usize,
    /// Nodes whose state could not be determined.
    pub inaccessible: usize,
}

/// How long a clean-up waits for another process that is cleaning up the same dead node.
const CLEANUP_WAIT: Duration = Duration::from_millis(500);

/// Removes the stale resources (ports, services, shared memory) of every dead node on this host
/// — those of processes killed with `kill -9` or crashed. Called by [`WireNodeBuilder::create`];
/// safe to call at any time (live nodes are not touched).
pub fn cleanup_dead_nodes() -> Result<CleanupReport, WireError> {
    let mut dead = Vec::new();
    let mut report = CleanupReport::default();
    Node::<ipc::Service>::list(super::domain::config()?, |state| {
        match state {
            NodeState::Alive(_) => report.alive += 1,
            NodeState::Dead(view) => dead.push(view),
            NodeState::Inaccessible(_) | NodeState::Undefined(_) => report.inaccessible += 1,
        }
        CallbackProgression::Continue
    })
    .map_err(|e| WireError::iceoryx(None, "Node::list", e))?;
    for view in dead {
        // A failure (permissions, another iceoryx2 version, another process still cleaning it
        // up) is reported, not an error: the node is someone else's to remove.
        match view.blocking_remove_stale_resources(CLEANUP_WAIT) {
            Ok(()) => report.cleaned += 1,
            Err(_) => report.failed += 1,
        }
    }
    Ok(report)
}

/// What iceoryx2's registry of this host's nodes says of one process's node.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NodeLiveness {
    /// Its process holds it.
    Alive,
    /// Its process died (`kill -9` or a crash) and nobody has removed its resources yet.
    Dead,
    /// No such node here (never created, left cleanly, or already cleaned up), or its state
    /// could not be read.
    Absent,
}

/// The state of the node of `role` instance `instance` in `run` on this host, from
/// `Node::list`: a node's process that died is seen dead at once (iceoryx2 reads it from the
/// node's monitor), whatever became of its pid. A node of another host or domain is Absent.
pub fn node_liveness(run: &str, role: Role, instance: u32) -> Result<NodeLiveness, WireError> {
    let name = node_name(&RunName::new(run)?, role, instance);
    let mut found = NodeLiveness::Absent;
    Node::<ipc::Service>::list(super::domain::config()?, |state| {
        let (details, liveness) = match &state {
            NodeState::Alive(view) => (view.details(), NodeLiveness::Alive),
            NodeState::Dead(view) => (view.details(), NodeLiveness::Dead),
            NodeState::Inaccessible(_) | NodeState::Undefined(_) => {
                return CallbackProgression::Continue;
            }
        };
        if details.as_ref().is_some_and(|d| d.name().as_str() == name) {
            found = liveness;
            // An alive one wins over a dead predecessor of the same name.
            if liveness == NodeLiveness::Alive {
                return CallbackProgression::Stop;
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| WireError::iceoryx(None, "Node::list", e))?;
    Ok(found)
}

/// The iceoryx2 name of a process's node: `smtgps/<run>/<role>-<instance>`.
fn node_name(run: &RunName, role: Role, instance: u32) -> String {
    format!("smtgps/{}/{}-{}", run, role.name(), instance)
}

/// A [`WaitSet`] built with signal handling disabled (see the module docs); attach
/// [`SliceSubscriber`]s and [`Subscriber`]s to wait on several channels at once.
pub fn waitset() -> Result<WaitSet<ipc::Service>, WireError> {
    WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| WireError::iceoryx(None, "WaitSet create", e))
}

/// Builds a [`WireNode`].
#[derive(Debug, Clone)]
pub struct WireNodeBuilder {
    run: String,
    role: Role,
    instance: u32,
    cleanup: bool,
    open_only: bool,
    mirrored: bool,
}

impl WireNodeBuilder {
    /// A node of `role` in run `run`.
    pub fn new(run: &str, role: Role) -> Self {
        WireNodeBuilder {
            run: run.to_string(),
            role,
            instance: 0,
            cleanup: true,
            open_only: false,
            mirrored: false,
        }
    }

    /// The instance of the role (sampler index), part of the node name.
    pub fn instance(mut self, instance: u32) -> Self {
        self.instance = instance;
        self
    }

    /// Whether [`cleanup_dead_nodes`] runs before the node is created (default true).
    pub fn cleanup_dead_nodes(mut self, cleanup: bool) -> Self {
        self.cleanup = cleanup;
        self
    }

    /// Whether the node only opens the run's services, never creates them (default false:
    /// `open_or_create`). The workers of a run are open-only: their supervisor creates every
    /// service before it starts them, so a service they do not find means the supervisor is gone
    /// ([`WireError::ServiceMissing`]), and a worker killed at any moment cannot leave a service
    /// half-created (see [`WireError::ServiceHalfCreated`]).
    pub fn open_only(mut self, open_only: bool) -> Self {
        self.open_only = open_only;
        self
    }

    /// Whether the run's services in this domain are mirrors that a tunnel made (default
    /// false): a sampler joining from another host opens them without the schema attribute,
    /// which iceoryx2's link does not carry over. Every message's schema version is still
    /// checked, so a process of another build is refused all the same. Only with
    /// [`WireNodeBuilder::open_only`].
    pub fn mirrored(mut self, mirrored: bool) -> Self {
        self.mirrored = mirrored;
        self
    }

    /// Cleans up dead nodes, then creates the node, named `smtgps/<run>/<role>-<instance>`,
    /// with signal handling disabled.
    pub fn create(self) -> Result<WireNode, WireError> {
        let run = RunName::new(&self.run)?;
        let cleanup = if self.cleanup {
            cleanup_dead_nodes()?
        } else {
            CleanupReport::default()
        };
        let name = node_name(&run, self.role, self.instance);
        let node_name =
            NodeName::new(&name).map_err(|e| WireError::iceoryx(None, "node name", e))?;
        let node = NodeBuilder::new()
            .config(super::domain::config()?)
            .name(&node_name)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| WireError::iceoryx(None, "node create", e))?;
        Ok(WireNode {
            node,
            run,
            role: self.role,
            instance: self.instance,
            cleanup,
            open_only: self.open_only,
            mirrored: self.mirrored,
        })
    }
}

/// The iceoryx2 node of one process in one run; the factory of its ports.
#[derive(Debug)]
pub struct WireNode {
    node: Node<ipc::Service>,
    run: RunName,
    role: Role,
    instance: u32,
    cleanup: CleanupReport,
    open_only: bool,
    mirrored: bool,
}

impl WireNode {
    /// Shorthand for `WireNodeBuilder::new(run, role).create()`.
    pub fn new(run: &str, role: Role) -> Result<Self, WireError> {
        WireNodeBuilder::new(run, role).create()
    }

    /// The run.
    pub fn run(&self) -> &RunName {
        &self.run
    }

    /// The role.
    pub fn role(&self) -> Role {
        self.role
    }

    /// The instance.
    pub fn instance(&self) -> u32 {
        self.instance
    }

    /// Whether the node only opens services (see [`WireNodeBuilder::open_only`]).
    pub fn opens_only(&self) -> bool {
        self.open_only
    }

    /// Whether it opens a tunnel's mirrors (see [`WireNodeBuilder::mirrored`]).
    pub fn mirrored(&self) -> bool {
        self.mirrored
    }

    /// What the clean-up before the node's creation found.
    pub fn cleanup_report(&self) -> CleanupReport {
        self.cleanup
    }

    /// The underlying iceoryx2 node (for tools; processes use the port factories below).
    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }
}
