//! The iceoryx2 domain a process works in: which shared memory it sees.
//!
//! By default every smtgps process of a host shares iceoryx2's defaults (prefix `iox2_`, root
//! path `/tmp/iceoryx2/`, or whatever iceoryx2's own config file says). Setting
//! [`DOMAIN_ENV`] (`SMTGPS_DOMAIN=NAME`, or `smtgps --domain NAME`) puts the process, and every
//! worker it spawns, in a domain of its own: prefix `iox2_NAME_` and root path
//! `/tmp/iceoryx2/domain-NAME/`. Processes of two domains do not see each other's nodes,
//! services or shared memory, as if they ran on two hosts; a Zenoh link tunnel in each domain
//! joins them (docs/design.md §9, `smtgps tunnel`).
//!
//! [`config`] is the one place the iceoryx2 config is taken from: every node, every node
//! listing and every tunnel of smtgps uses it.

use std::sync::OnceLock;

use iceoryx2::config::Config;
use iceoryx2::prelude::{FileName, Path as IoxPath, SemanticString};

use super::error::WireError;

/// The event id a publisher's send notifies with.
pub(crate) const EVENT_SENT: usize = 1;
/// The largest event id of a channel's event service.
pub(crate) const EVENT_ID_MAX: usize = 15;

/// The environment variable naming the domain (unset or empty: iceoryx2's default domain).
pub const DOMAIN_ENV: &str = "SMTGPS_DOMAIN";

/// The longest domain name.
pub const MAX_DOMAIN_NAME: usize = 32;

/// The domain of this process (from [`DOMAIN_ENV`]; `None`: iceoryx2's default).
pub fn current() -> Option<String> {
    std::env::var(DOMAIN_ENV).ok().filter(|d| !d.is_empty())
}

/// Checks a domain name: 1 to [`MAX_DOMAIN_NAME`] ASCII letters, digits, `-` or `_` (it becomes
/// part of file names).
pub fn check_name(name: &str) -> Result<(), WireError> {
    let ok = !name.is_empty()
        && name.len() <= MAX_DOMAIN_NAME
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_');
    if ok {
        Ok(())
    } else {
        Err(WireError::Config(format!(
            "{DOMAIN_ENV}={name:?} is not a domain name: use 1 to {MAX_DOMAIN_NAME} ASCII letters, \
             digits, '-' or '_'"
        )))
    }
}

/// The iceoryx2 config of domain `name`: iceoryx2's defaults with prefix `iox2_<name>_` and
/// root path `/tmp/iceoryx2/domain-<name>/`.
pub fn config_of(name: &str) -> Result<Config, WireError> {
    check_name(name)?;
    let mut config = Config::default();
    let prefix = format!("iox2_{name}_");
    config.global.prefix = FileName::new(prefix.as_bytes())
        .map_err(|e| WireError::Config(format!("domain prefix {prefix:?}: {e:?}")))?;
    let root = format!("/tmp/iceoryx2/domain-{name}/");
    config.global.set_root_path(
        &IoxPath::new(root.as_bytes())
            .map_err(|e| WireError::Config(format!("domain root path {root:?}: {e:?}")))?,
    );
    Ok(config)
}

/// The iceoryx2 config every smtgps node and node listing of this process uses: the domain's
/// ([`config_of`]) when [`DOMAIN_ENV`] names one, else iceoryx2's global config. A bad domain
/// name is an error on the first call and on every later one.
pub fn config() -> Result<&'static Config, WireError> {
    static DOMAIN: OnceLock<Result<Option<Config>, String>> = OnceLock::new();
    let domain = DOMAIN.get_or_init(|| match current() {
        None => Ok(None),
        Some(name) => config_of(&name).map(Some).map_err(|e| e.to_string()),
    });
    match domain {
        Ok(Some(config)) => Ok(config),
        Ok(None) => Ok(Config::global_config()),
        Err(e) => Err(WireError::Config(e.clone())),
    }
}

/// The iceoryx2 config a tunnel of this domain works with: [`config`] with the defaults that
/// iceoryx2's link gives the services it mirrors raised to the largest limits of any channel
/// (and the event settings every channel uses). The link carries a service's types across but
/// not its limits or attributes: a mirror made with iceoryx2's plain defaults (2 publishers, no
/// history, a queue of 2) could be opened by no smtgps process, and would lose the task
/// assignment's history and most rollout requests. Mirrors of these defaults admit every
/// channel's ports (see [`WireNodeBuilder::mirrored`](super::WireNodeBuilder::mirrored)).
pub fn tunnel_config() -> Result<Config, WireError> {
    use super::channel::Channel;
    let mut config = config()?.clone();
    let all = Channel::ALL.map(Channel::limits);
    let most = |f: fn(&super::channel::Limits) -> usize| all.iter().map(f).max().unwrap_or(1);
    let p = &mut config.defaults.publish_subscribe;
    p.max_publishers = most(|l| l.max_publishers);
    p.max_subscribers = most(|l| l.max_subscribers);
    p.max_nodes = most(|l| l.max_nodes);
    p.subscriber_max_buffer_size = most(|l| l.subscriber_buffer);
    p.subscriber_max_borrowed_samples = most(|l| l.subscriber_borrowed);
    p.publisher_history_size = most(|l| l.history);
    p.publisher_max_loaned_samples = most(|l| l.publisher_loans);
    p.enable_safe_overflow = true;
    let e = &mut config.defaults.event;
    e.max_notifiers = most(|l| l.max_publishers);
    e.max_listeners = most(|l| l.max_subscribers);
    e.max_nodes = most(|l| l.max_nodes);
    e.event_id_max_value = EVENT_ID_MAX;
    e.deadline = None;
    e.notifier_created_event = None;
    e.notifier_dropped_event = None;
    e.notifier_dead_event = None;
    Ok(config)
}

/// Where this process runs, as a 32-bit fingerprint (FNV-1a) of its host name and domain,
/// never 0: two processes of one host and one domain have the same place, processes of two
/// hosts or two domains (almost surely) not.
pub fn place() -> u32 {
    static PLACE: OnceLock<u32> = OnceLock::new();
    *PLACE.get_or_init(|| place_of(&host_name(), current().as_deref().unwrap_or("")))
}

/// The place of host `host` and domain `domain` (see [`place`]).
pub fn place_of(host: &str, domain: &str) -> u32 {
    let mut h: u32 = 0x811c_9dc5;
    for b in host.bytes().chain([b'/']).chain(domain.bytes()) {
        h ^= u32::from(b);
        h = h.wrapping_mul(0x0100_0193);
    }
    h.max(1)
}

/// The host's name (the kernel's, else `HOSTNAME`, else "localhost").
pub fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .map(|h| h.trim().to_string())
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "localhost".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_domain_has_its_own_prefix_and_root_path() {
        let a = config_of("a").unwrap();
        let b = config_of("host-b_2").unwrap();
        assert_eq!(a.global.prefix.as_bytes(), b"iox2_a_");
        assert_eq!(a.global.root_path().as_bytes(), b"/tmp/iceoryx2/domain-a/");
        assert_eq!(b.global.prefix.as_bytes(), b"iox2_host-b_2_");
        assert_ne!(a.global.service_dir(), b.global.service_dir());
        assert_ne!(a.global.node_dir(), Config::default().global.node_dir());
    }

    #[test]
    fn a_tunnels_mirrors_admit_every_channels_ports() {
        use crate::channel::Channel;
        let c = tunnel_config().unwrap();
        let (p, e) = (&c.defaults.publish_subscribe, &c.defaults.event);
        for ch in Channel::ALL {
            let l = ch.limits();
            assert!(p.max_publishers >= l.max_publishers, "{ch}");
            assert!(p.max_subscribers >= l.max_subscribers, "{ch}");
            assert!(p.max_nodes >= l.max_nodes, "{ch}");
            assert!(p.subscriber_max_buffer_size >= l.subscriber_buffer, "{ch}");
            assert!(
                p.subscriber_max_borrowed_samples >= l.subscriber_borrowed,
                "{ch}"
            );
            assert!(p.publisher_history_size >= l.history, "{ch}");
            assert!(e.max_notifiers >= l.max_publishers && e.max_listeners >= l.max_subscribers);
        }
        assert!(p.enable_safe_overflow);
        assert_eq!(e.event_id_max_value, EVENT_ID_MAX);
    }

    #[test]
    fn places_differ_by_host_and_by_domain() {
        let here = place_of("host-a", "");
        assert_eq!(here, place_of("host-a", ""));
        assert_ne!(here, place_of("host-b", ""));
        assert_ne!(here, place_of("host-a", "b"));
        // The separator keeps (host, domain) pairs apart.
        assert_ne!(place_of("ab", "c"), place_of("a", "bc"));
        assert_ne!(place(), 0);
    }

    #[test]
    fn a_bad_domain_name_is_refused_with_the_rule() {
        for bad in ["", "a/b", "a b", &"x".repeat(MAX_DOMAIN_NAME + 1), "é"] {
            let e = config_of(bad).unwrap_err().to_string();
            assert!(e.contains("is not a domain name"), "{bad:?}: {e}");
        }
    }
}
