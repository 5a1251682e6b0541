//! Files that are complete or absent: a run's checkpoints and results must survive a kill or a
//! power cut at any moment, so that `smtgps run --resume` never takes half a file as valid.

use std::io::Write as _;
use std::path::Path;

/// Writes `bytes` to `path` so that a reader (after any crash) finds either the old file or
/// the whole new one: into `<path>.tmp` beside it, flushed to the disk (fsync), renamed over
/// `path`, and the directory flushed so the rename itself is durable.
pub fn write_durably(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = std::path::PathBuf::from(tmp);
    let written = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()
    })();
    if let Err(e) = written.and_then(|()| std::fs::rename(&tmp, path)) {
        // A full or read-only disk: the old file stands, and no partial copy is left beside it.
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    if let Some(dir) = path.parent() {
        let dir = if dir.as_os_str().is_empty() {
            Path::new(".")
        } else {
            dir
        };
        // A directory opens read-only on Unix; where it cannot be synced the rename stands.
        if let Ok(d) = std::fs::File::open(dir) {
            let _ = d.sync_all();
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The new content replaces the old whole, no temporary file is left, and a directory that
    /// does not exist is an error naming nothing half-written.
    #[test]
    fn a_durable_write_replaces_the_file_whole() {
        let dir = std::env::temp_dir().join(format!("smtgps-durable-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("f.csv");
        write_durably(&path, b"old\n").unwrap();
        write_durably(&path, b"new, longer\n").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"new, longer\n");
        assert!(!dir.join("f.csv.tmp").exists());
        assert!(write_durably(&dir.join("missing").join("f.csv"), b"x").is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
