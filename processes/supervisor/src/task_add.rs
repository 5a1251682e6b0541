//! Tasks on the fly: `smtgps task add --run <name> <values…>` queues a new task condition into a
//! running job (the paper's motivation: tasks arrive at any time).
//!
//! The run's own `config.toml` (which every worker reads) is the one record of its tasks. The
//! command appends the condition to `env.conditions` and its index to `run.task_order`, keeping
//! the file's comments and layout, and validates the result as any config is validated, so a
//! malformed condition is refused with the key and the reason and the job goes on untouched.
//! The file is replaced atomically under a lock, so two commands at once add both conditions.
//! The supervisor reloads the file before each task and learns what was added after the tasks
//! before it; a worker that meets a condition index it does not know reloads the file too, and
//! a restarted worker reads it at start-up.

use std::fs::File;
use std::path::{Path, PathBuf};

use smtgps_process::{ProcessError, process_alive};
use smtgps_shared::config::Config;
use toml_edit::{Array, DocumentMut, Item, Value};

use crate::status::read_status;

/// A condition added to a run.
#[derive(Debug, Clone, PartialEq)]
pub struct Added {
    /// Its index in `env.conditions`.
    pub condition: usize,
    /// Its task number (1-based) in `run.task_order`.
    pub task: usize,
}

/// `text` (a config) with `values` appended to `env.conditions` and its index to
/// `run.task_order`, checked as a config (`file` names it in errors).
pub fn with_condition(
    text: &str,
    values: &[f64],
    file: &Path,
) -> Result<(String, Config, Added), ProcessError> {
    let refuse = |why: String| {
        ProcessError::Usage(format!(
            "condition {values:?} refused: {why}; the run goes on"
        ))
    };
    let mut doc: DocumentMut = text
        .parse()
        .map_err(|e| refuse(format!("{}: {e}", file.display())))?;
    let array = |doc: &mut DocumentMut, table: &str, key: &str| -> Result<Array, ProcessError> {
        match doc.get(table).and_then(|t| t.get(key)) {
            Some(Item::Value(Value::Array(a))) => Ok(a.clone()),
            _ => Err(refuse(format!(
                "{}: {table}.{key} is not an array",
                file.display()
            ))),
        }
    };
    let mut conditions = array(&mut doc, "env", "conditions")?;
    let mut order = array(&mut doc, "run", "task_order")?;
    let condition = conditions.len();
    let mut row = Array::new();
    for &v in values {
        row.push(v);
    }
    conditions.push(row);
    order.push(condition as i64);
    let task = order.len();
    doc["env"]["conditions"] = Item::Value(Value::Array(conditions));
    doc["run"]["task_order"] = Item::Value(Value::Array(order));
    let new_text = doc.to_string();
    let config = Config::parse(&new_text, file).map_err(|e| refuse(e.to_string()))?;
    if !smtgps_shared::method::choice::serving(&config).grows {
        return Err(refuse(format!(
            "a run of {} ([policy] mode = \"{}\") trains every condition from its start, so none can be added to it",
            config.policy().mode.label(),
            config.policy().mode.name()
        )));
    }
    Ok((new_text, config, Added { condition, task }))
}

/// Adds `values` to the live run `run` whose directory is `dir`: refused when the run is not
/// running or the condition is malformed.
pub fn add(run: &str, dir: &Path, live: bool, values: &[f64]) -> Result<Added, ProcessError> {
    let status = read_status(dir).map_err(|e| {
        ProcessError::Usage(format!(
            "{e}\n(no status of run '{run}' in {}: is the name right (see `smtgps list`), or was it started with --out DIR? then pass the same --out)",
            dir.display()
        ))
    })?;
    if status.state != "running" || !live || !process_alive(status.supervisor_pid) {
        return Err(ProcessError::Usage(format!(
            "run '{run}' is not running ({}); tasks can be added to a live run only",
            status.state
        )));
    }
    let path = dir.join("config.toml");
    let lock_path = dir.join("config.toml.lock");
    let lock = File::create(&lock_path).map_err(|e| ProcessError::io(lock_path.display(), e))?;
    lock.lock()
        .map_err(|e| ProcessError::io(lock_path.display(), e))?;
    let text = std::fs::read_to_string(&path).map_err(|e| ProcessError::io(path.display(), e))?;
    let (new_text, _, added) = with_condition(&text, values, &path)?;
    replace(&path, &new_text)?;
    Ok(added)
}

/// Writes `text` into `path` atomically (beside, then renamed).
fn replace(path: &Path, text: &str) -> Result<(), ProcessError> {
    let tmp = PathBuf::from(format!("{}.tmp", path.display()));
    std::fs::write(&tmp, text).map_err(|e| ProcessError::io(tmp.display(), e))?;
    std::fs::rename(&tmp, path).map_err(|e| ProcessError::io(path.display(), e))
}

/// The config in `path` if it is `current` with conditions and tasks added (None: unchanged);
/// any other change is refused (the run keeps `current`).
pub fn reload(current: &Config, path: &Path) -> Result<Option<Config>, String> {
    let new = Config::load(path).map_err(|e| e.to_string())?;
    if &new == current {
        return Ok(None);
    }
    let (n_cond, n_task) = (current.conditions().len(), current.run().task_order.len());
    let mut cut = new.clone();
    match &mut cut {
        Config::Pendulum(c) => {
            c.env.conditions.truncate(n_cond);
            c.run.task_order.truncate(n_task);
        }
        Config::Peg(c) => {
            c.env.conditions.truncate(n_cond);
            c.run.task_order.truncate(n_task);
        }
    }
    if &cut != current {
        return Err(format!(
            "{} changed in more than its added tasks; the change is ignored (only `smtgps task add` may change a running job's config)",
            path.display()
        ));
    }
    Ok(Some(new))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A run directory's config.toml of the shipped pendulum config: the resolved config.
    fn shipped() -> (String, PathBuf) {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/pendulum.toml");
        let (_, text) = Config::load_resolved(&path, &[]).unwrap();
        (text, path)
    }

    #[test]
    fn a_condition_is_appended_with_its_task_and_the_comments_kept() {
        let (text, path) = shipped();
        let (new, config, added) = with_condition(&text, &[0.6, 0.5], &path).unwrap();
        assert_eq!(
            added,
            Added {
                condition: 4,
                task: 5
            }
        );
        assert_eq!(config.run().task_order, [0, 1, 2, 3, 4]);
        let c = config.conditions();
        assert!((c[4][0] - 0.6 * std::f64::consts::PI).abs() < 1e-12 && c[4][1] == 0.5);
        // Everything else is the file as it was, comments included.
        assert!(new.starts_with("# The resolved config of "));
        assert!(new.contains("gravity = 10.0  # default"));
        let old = Config::parse(&text, &path).unwrap();
        let dir = std::env::temp_dir().join(format!("smtgps-task-add-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("config.toml");
        std::fs::write(&file, &new).unwrap();
        assert_eq!(reload(&old, &file).unwrap(), Some(config.clone()));
        assert_eq!(reload(&config, &file).unwrap(), None);
        // Another change than added tasks is refused.
        let changed = new.replace("samples = 10 ", "samples = 11 ");
        assert_ne!(changed, new);
        std::fs::write(&file, changed).unwrap();
        assert!(
            reload(&old, &file)
                .unwrap_err()
                .contains("more than its added tasks")
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_malformed_condition_is_refused_with_the_key() {
        let (text, path) = shipped();
        let e = with_condition(&text, &[0.6], &path)
            .unwrap_err()
            .to_string();
        assert!(e.contains("refused") && e.contains("conditions"), "{e}");
        let e = with_condition(&text, &[f64::NAN, 0.0], &path)
            .unwrap_err()
            .to_string();
        assert!(e.contains("conditions[4][0]"), "{e}");
        // An MDGPS run trains every condition from its start: none is added.
        let mdgps = text.replace("mode = \"smtgps\"", "mode = \"mdgps\"");
        assert_ne!(mdgps, text);
        let e = with_condition(&mdgps, &[0.6, 0.0], &path)
            .unwrap_err()
            .to_string();
        assert!(e.contains("MDGPS") && e.contains("run goes on"), "{e}");
    }
}
