//! `smtgps tunnel --run NAME`: joins this host's iceoryx2 domain to another's over Zenoh, for
//! one run's services only (feature `remote`).
//!
//! It embeds iceoryx2's link tunnel (`iceoryx2-link-tunnel` over
//! `iceoryx2-integrations-zenoh-link-carrier`): the run's services of this domain are offered
//! to the peers, and theirs are mirrored here, so a sampler on another host opens the run's
//! services as if it ran beside the supervisor (docs/design.md §9). Every round it moves what
//! was published, then sleeps `poll`; every [`DISCOVERY_PERIOD`] it also looks for new services. Only `smtgps/NAME/*` crosses,
//! as `iox2-link-tunnel-zenoh --allow 'smtgps/NAME/*'` would do.
//!
//! Upstream calls the link a prototype that assumes trusted peers and a trusted network:
//! nothing on a bridged service is authenticated or encrypted.

use std::path::PathBuf;
use std::time::Duration;

use iceoryx2::prelude::*;
use iceoryx2_integrations_zenoh_link_carrier::ZenohCarrier;
use iceoryx2_link::Link;
use iceoryx2_link_tunnel::Tunnel;
use smtgps_process::{ProcessError, is_shutdown};
use smtgps_wire::{RunName, domain};

/// How often the tunnel looks for new services on either side (what was published moves every
/// poll).
pub const DISCOVERY_PERIOD: Duration = Duration::from_millis(50);

/// What `smtgps tunnel` is started with.
#[derive(Debug, Clone)]
pub struct TunnelOptions {
    /// The run whose services cross.
    pub run: String,
    /// A Zenoh config file (JSON5); the endpoints below are added to it.
    pub zenoh_config: Option<PathBuf>,
    /// Zenoh endpoints to connect to, e.g. `tcp/10.0.0.2:7447`.
    pub connect: Vec<String>,
    /// Zenoh endpoints to listen on, e.g. `tcp/0.0.0.0:7447`.
    pub listen: Vec<String>,
    /// Milliseconds between two rounds of discovery and propagation.
    pub poll_ms: u64,
}

/// The Zenoh config of `opts`: its file (or Zenoh's defaults) with the endpoints added. With an
/// endpoint given, multicast scouting is off: the peers are the ones named.
pub fn zenoh_config(opts: &TunnelOptions) -> Result<zenoh::Config, ProcessError> {
    let bad = |what: &str, e: &dyn std::fmt::Display| {
        ProcessError::Usage(format!("smtgps tunnel: {what}: {e}"))
    };
    let mut config = match &opts.zenoh_config {
        Some(path) => zenoh::Config::from_file(path)
            .map_err(|e| bad(&format!("the Zenoh config {}", path.display()), &e))?,
        None => zenoh::Config::default(),
    };
    let list = |endpoints: &[String]| {
        serde_json::to_string(endpoints).unwrap_or_else(|_| "[]".to_string())
    };
    if !opts.connect.is_empty() {
        config
            .insert_json5("connect/endpoints", &list(&opts.connect))
            .map_err(|e| bad("--connect (e.g. tcp/10.0.0.2:7447)", &e))?;
    }
    if !opts.listen.is_empty() {
        config
            .insert_json5("listen/endpoints", &list(&opts.listen))
            .map_err(|e| bad("--listen (e.g. tcp/0.0.0.0:7447)", &e))?;
    }
    if !opts.connect.is_empty() || !opts.listen.is_empty() {
        config
            .insert_json5("scouting/multicast/enabled", "false")
            .map_err(|e| bad("scouting", &e))?;
    }
    Ok(config)
}

/// Whether service `name` belongs to run `run` (and so crosses the tunnel).
pub fn crosses(run: &RunName, name: &str) -> bool {
    name.strip_prefix("smtgps/")
        .and_then(|rest| rest.strip_prefix(run.as_str()))
        .is_some_and(|rest| rest.starts_with('/'))
}

/// Runs the tunnel until Ctrl-C (or SIGTERM).
pub fn run(opts: &TunnelOptions) -> Result<(), ProcessError> {
    let run = RunName::new(&opts.run)?;
    // The domain's config, with the defaults the link gives its mirrors raised to what every
    // channel needs.
    let iceoryx = &domain::tunnel_config()?;
    let zenoh = zenoh_config(opts)?;
    // Not under smtgps/NAME/: the tunnel is no process of the run (a run may start after it,
    // and `smtgps list` shows the run's own processes).
    let node_name = NodeName::new(&format!("smtgps-tunnel/{run}"))
        .map_err(|e| ProcessError::Internal(format!("tunnel node name: {e:?}")))?;
    let node = NodeBuilder::new()
        .config(iceoryx)
        .name(&node_name)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| ProcessError::Internal(format!("the tunnel's iceoryx2 node: {e:?}")))?;
    let carrier = ZenohCarrier::create(zenoh).map_err(|e| {
        ProcessError::Usage(format!(
            "smtgps tunnel: the Zenoh session could not start ({e:?}): is the --listen port free \
             and the --connect address right?"
        ))
    })?;
    let filter_run = run.clone();
    let mut link = Link::new(node, Tunnel::new(carrier, iceoryx))
        .with_filter(move |name: &ServiceName| crosses(&filter_run, name.as_str()));
    let domain_text = domain::current().map_or("the default iceoryx2 domain".into(), |d| {
        format!("iceoryx2 domain '{d}'")
    });
    eprintln!(
        "smtgps tunnel: run '{run}' of {domain_text}, services smtgps/{run}/*, connect {:?}, \
         listen {:?}; Ctrl-C stops it",
        opts.connect, opts.listen
    );
    let poll = Duration::from_millis(opts.poll_ms.max(1));
    let mut warned = false;
    let mut last_discovery: Option<std::time::Instant> = None;
    while !is_shutdown() {
        // Discovery (listing services here and there) costs milliseconds; what was published
        // moves every round.
        let discovered = if last_discovery.is_none_or(|t| t.elapsed() >= DISCOVERY_PERIOD) {
            last_discovery = Some(std::time::Instant::now());
            link.discover()
                .map(|_| ())
                .map_err(|e| format!("discovery: {e:?}"))
        } else {
            Ok(())
        };
        let moved = link.propagate().map_err(|e| format!("propagation: {e:?}"));
        // A failing round is said once, and the tunnel goes on: a peer may come back.
        match (discovered, moved) {
            (Ok(_), Ok(_)) => warned = false,
            (Err(e), _) | (_, Err(e)) if !warned => {
                eprintln!("smtgps tunnel: {e}; retrying");
                warned = true;
            }
            _ => {}
        }
        std::thread::sleep(poll);
    }
    eprintln!("smtgps tunnel: stopped");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_runs_own_services_cross() {
        let run = RunName::new("pend").unwrap();
        assert!(crosses(&run, "smtgps/pend/trajectory"));
        assert!(crosses(&run, "smtgps/pend/heartbeat"));
        assert!(!crosses(&run, "smtgps/pend2/trajectory"));
        assert!(!crosses(&run, "smtgps/pen/trajectory"));
        assert!(!crosses(&run, "other/pend/trajectory"));
        assert!(!crosses(&run, "smtgps/pend"));
    }

    #[test]
    fn endpoints_go_into_the_zenoh_config_and_turn_scouting_off() {
        let opts = TunnelOptions {
            run: "r".into(),
            zenoh_config: None,
            connect: vec!["tcp/127.0.0.1:7447".into()],
            listen: vec![],
            poll_ms: 1,
        };
        let c = zenoh_config(&opts).unwrap();
        let text = format!("{c}");
        assert!(text.contains("tcp/127.0.0.1:7447"), "{text}");
        let bad = TunnelOptions {
            connect: vec!["no-protocol".into()],
            ..opts
        };
        let e = zenoh_config(&bad).unwrap_err().to_string();
        assert!(e.contains("--connect"), "{e}");
    }
}
