//! What the workers leave in the run directory beside the results: their compute times
//! (`compute-<worker>.txt`) and their environment steps (`steps-<worker>.txt`).

use std::path::Path;
use std::time::Duration;

/// The `<prefix><worker>.txt` files of the run directory: (worker, contents), sorted.
fn worker_files(dir: &Path, prefix: &str) -> Vec<(String, String)> {
    let mut out = Vec::new();
    let Ok(entries) = std::fs::read_dir(dir) else {
        return out;
    };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        if let Some(who) = name
            .strip_prefix(prefix)
            .and_then(|n| n.strip_suffix(".txt"))
            && let Ok(text) = std::fs::read_to_string(e.path())
        {
            out.push((who.to_string(), text));
        }
    }
    out.sort();
    out
}

/// The compute times the workers wrote into the run directory, by file name.
pub fn read_compute(dir: &Path) -> Vec<(String, Duration)> {
    worker_files(dir, "compute-")
        .into_iter()
        .filter_map(|(who, text)| Some((who, Duration::from_nanos(text.trim().parse().ok()?))))
        .collect()
}

/// The environment steps the workers wrote into the run directory (`steps-<worker>.txt`, one
/// `phase<TAB>count` line each), as (worker, phase, steps), sorted.
pub fn read_steps(dir: &Path) -> Vec<(String, String, u64)> {
    let mut out = Vec::new();
    for (who, text) in worker_files(dir, "steps-") {
        for line in text.lines() {
            if let Some((phase, n)) = line.split_once('\t')
                && let Ok(n) = n.trim().parse::<u64>()
            {
                out.push((who.clone(), phase.to_string(), n));
            }
        }
    }
    out
}
