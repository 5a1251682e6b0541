//! The smtgps jobs running on this host, read from iceoryx2's node registry: every process of a
//! run registers a node named `smtgps/<run>/<role>-<instance>` (the supervisor too), so the live
//! nodes name the live runs and their processes.

use std::collections::BTreeMap;

use iceoryx2::node::{NodeState, NodeView};
use iceoryx2::prelude::*;

/// One live process of a run.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct LiveProcess {
    /// `<role>-<instance>`, e.g. `sampler-1`.
    pub name: String,
    /// Its process id.
    pub pid: u32,
}

/// The live smtgps processes on this host, by run name (sorted).
pub fn live_runs() -> BTreeMap<String, Vec<LiveProcess>> {
    crate::quiet_iceoryx();
    let mut runs: BTreeMap<String, Vec<LiveProcess>> = BTreeMap::new();
    // A bad SMTGPS_DOMAIN is reported by the first node the command makes.
    let Ok(config) = smtgps_wire::domain::config() else {
        return runs;
    };
    let _ = Node::<ipc::Service>::list(config, |state| {
        if let NodeState::Alive(view) = &state
            && let Some(d) = view.details()
            && let Some((run, process)) = split_node_name(d.name().as_str())
        {
            runs.entry(run.to_string()).or_default().push(LiveProcess {
                name: process.to_string(),
                pid: view
                    .id()
                    .pid::<ipc::Service>()
                    .map_or(0, |p| p.value() as u32),
            });
        }
        CallbackProgression::Continue
    });
    for p in runs.values_mut() {
        p.sort();
    }
    runs
}

/// What `smtgps clean` removed.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct CleanReport {
    /// Dead nodes whose resources were removed.
    pub nodes: usize,
    /// Dead nodes whose resources could not be removed.
    pub failed: usize,
    /// Run-name locks no live run held, removed.
    pub locks: Vec<String>,
}

impl CleanReport {
    /// The lines `smtgps clean` prints.
    pub fn text(&self) -> String {
        let mut s = format!(
            "removed the resources of {} dead node(s){}\n",
            self.nodes,
            if self.failed > 0 {
                format!(
                    "; {} could not be removed (permissions or another iceoryx2 version)",
                    self.failed
                )
            } else {
                String::new()
            }
        );
        s.push_str(&if self.locks.is_empty() {
            "no stale run-name lock\n".to_string()
        } else {
            format!(
                "removed the stale run-name lock(s) of: {}\n",
                self.locks.join(", ")
            )
        });
        s
    }
}

/// Removes what dead runs left: dead nodes' iceoryx2 resources, and the lock files of run names
/// that no live supervisor holds (the lock of a live run is held, so it stays).
pub fn clean() -> Result<CleanReport, crate::ProcessError> {
    crate::quiet_iceoryx();
    let r = smtgps_wire::cleanup_dead_nodes()?;
    let mut report = CleanReport {
        nodes: r.cleaned,
        failed: r.failed,
        locks: Vec::new(),
    };
    let dir = std::env::temp_dir().join("smtgps-runs");
    for entry in std::fs::read_dir(&dir).into_iter().flatten().flatten() {
        let path = entry.path();
        let Some(run) = path
            .file_name()
            .and_then(|n| n.to_str())
            .and_then(|n| n.strip_suffix(".lock"))
        else {
            continue;
        };
        let Ok(file) = std::fs::OpenOptions::new().write(true).open(&path) else {
            continue;
        };
        if file.try_lock().is_ok() && std::fs::remove_file(&path).is_ok() {
            report.locks.push(run.to_string());
        }
    }
    report.locks.sort();
    Ok(report)
}

/// `smtgps/<run>/<process>` → (run, process).
pub fn split_node_name(name: &str) -> Option<(&str, &str)> {
    let rest = name.strip_prefix("smtgps/")?;
    let (run, process) = rest.split_once('/')?;
    (!run.is_empty() && !process.is_empty() && !process.contains('/')).then_some((run, process))
}

/// The `smtgps list` table: one line per run with its processes and their pids.
pub fn list_text(runs: &BTreeMap<String, Vec<LiveProcess>>) -> String {
    if runs.is_empty() {
        return "no smtgps jobs are running on this host\n".to_string();
    }
    let mut s = String::from("run\tprocesses (pid)\n");
    for (run, procs) in runs {
        let list: Vec<String> = procs
            .iter()
            .map(|p| format!("{} ({})", p.name, p.pid))
            .collect();
        s.push_str(&format!("{run}\t{}\n", list.join(", ")));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clean_removes_unheld_run_locks_and_keeps_held_ones() {
        let dir = std::env::temp_dir().join("smtgps-runs");
        std::fs::create_dir_all(&dir).unwrap();
        let pid = std::process::id();
        let (free, held) = (format!("unit-{pid}-free"), format!("unit-{pid}-held"));
        std::fs::write(dir.join(format!("{free}.lock")), "1").unwrap();
        let lock = std::fs::File::create(dir.join(format!("{held}.lock"))).unwrap();
        lock.try_lock().unwrap();
        let report = clean().unwrap();
        assert!(report.locks.contains(&free), "{report:?}");
        assert!(!report.locks.contains(&held), "{report:?}");
        assert!(!dir.join(format!("{free}.lock")).exists());
        assert!(dir.join(format!("{held}.lock")).exists());
        assert!(report.text().contains(&free));
        drop(lock);
        let _ = std::fs::remove_file(dir.join(format!("{held}.lock")));
    }

    #[test]
    fn node_names_split_into_run_and_process() {
        assert_eq!(
            split_node_name("smtgps/default/sampler-1"),
            Some(("default", "sampler-1"))
        );
        assert_eq!(split_node_name("smtgps/default"), None);
        assert_eq!(split_node_name("other/default/sampler-1"), None);
        assert_eq!(split_node_name("smtgps//sampler-1"), None);
        let mut runs = BTreeMap::new();
        assert!(list_text(&runs).contains("no smtgps jobs"));
        runs.insert(
            "a".to_string(),
            vec![LiveProcess {
                name: "supervisor-0".into(),
                pid: 7,
            }],
        );
        assert_eq!(
            list_text(&runs),
            "run\tprocesses (pid)\na\tsupervisor-0 (7)\n"
        );
    }
}
