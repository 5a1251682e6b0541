//! What an MDGPS run keeps on disk between its iterations, so that it resumes like any method
//! (docs/design.md §3, "Resuming MDGPS"). Unlike SMT-GPS, whose workers start each task afresh,
//! MDGPS's state is spread over the workers until its end; each writes its part after
//! iteration k (n = k + 1 iterations done), durably, into the run directory:
//!
//! - `ilqr-after-iterationN.bin`: every condition's [`super::ConditionState`] (the controller to
//!   sample next, η, the step multiplier, the controller that drew the samples with its fit);
//! - `fitter-after-iterationN.bin`: every condition's GMM prior
//!   ([`crate::model::dynamics::GmmPrior`]);
//! - `learner-after-iterationN.bin`: the learner's state file (`policy::file`: θ, Adam, the
//!   normalisation).
//!
//! A run resumes after the last iteration n that has all three files and its rows in
//! `mdgps.csv`. A worker removes its file of n − 2 once that of n is written: by then
//! iteration n − 1 is complete everywhere (the schedule runs iteration n's steps only after
//! iteration n − 1's report), so the resume point is never behind the files kept.
//!
//! # Format of the ilqr's and the fitter's files (version 1)
//! Little-endian ([`crate::codec`]): the 8 bytes `SMTGPSIT`, u32 version, u8 worker (1 ilqr,
//! 2 fitter), u64 iterations done, u64 T, dX, dU, u64 run seed, u64 count; then per condition
//! its u32 task and its state. Nothing may follow.

use std::path::{Path, PathBuf};

use crate::codec::{CodecError, Reader, Writer};
use crate::config::Config;
use crate::model::dynamics::GmmPrior;
use crate::policy::PolicyLearner;
use crate::shape::Shape;

use super::ConditionState;

/// The first 8 bytes of an iteration state file.
pub const MAGIC: &[u8; 8] = b"SMTGPSIT";
/// The format version this build writes and reads.
pub const VERSION: u32 = 1;

/// The worker whose state a file holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Keeper {
    /// The ilqr: every condition's controller, η, step multiplier and last fit.
    Optimiser,
    /// The dynamics-fitter: every condition's GMM prior.
    Fitter,
    /// The learner: its state file.
    Learner,
}

impl Keeper {
    fn code(self) -> u8 {
        match self {
            Keeper::Optimiser => 1,
            Keeper::Fitter => 2,
            Keeper::Learner => 3,
        }
    }

    /// The file's name prefix.
    fn prefix(self) -> &'static str {
        match self {
            Keeper::Optimiser => "ilqr",
            Keeper::Fitter => "fitter",
            Keeper::Learner => "learner",
        }
    }

    /// Every keeper, in the order the files are checked.
    pub const ALL: [Keeper; 3] = [Keeper::Optimiser, Keeper::Fitter, Keeper::Learner];

    /// Its file after `done` iterations in the run directory `dir`.
    pub fn path(self, dir: &Path, done: usize) -> PathBuf {
        dir.join(format!("{}-after-iteration{done}.bin", self.prefix()))
    }

    /// Whether `name` is one of its files (any iteration).
    pub fn owns(self, name: &str) -> bool {
        name.strip_prefix(self.prefix())
            .and_then(|r| r.strip_prefix("-after-iteration"))
            .and_then(|r| r.strip_suffix(".bin"))
            .is_some_and(|n| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()))
    }
}

/// Why an iteration state file could not be written or read; each names the file and the fix.
#[derive(Debug, thiserror::Error)]
pub enum StateError {
    /// The file could not be written or read.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating system's error.
        source: std::io::Error,
    },
    /// The file is not the state the resumed run needs (another worker's, another run's, or
    /// one of another format version).
    #[error(
        "{}: {what} {found}, the resumed run needs {expected}; resume from the run directory that wrote it, or start the run again",
        path.display()
    )]
    Mismatch {
        /// The file.
        path: PathBuf,
        /// What differs.
        what: &'static str,
        /// What the file holds.
        found: String,
        /// What the run needs.
        expected: String,
    },
    /// The file is cut or damaged.
    #[error("{}: {source}; start the run again (a kill leaves no half-written file, so the disk or a copy damaged it)", path.display())]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// Where and what.
        source: CodecError,
    },
    /// The learner's state file does not load under the run's config.
    #[error("{}: {reason}; resume with the config the run wrote, or start the run again", path.display())]
    Learner {
        /// The file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
}

/// The header every iteration state file starts with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StateHeader {
    /// Whose state.
    pub keeper: Keeper,
    /// Iterations done.
    pub done: usize,
    /// The run's (T, dX, dU).
    pub shape: Shape,
    /// The run seed.
    pub seed: u64,
    /// The run's units (conditions): a file holds the state of each of tasks 0..units, once.
    pub units: usize,
}

impl StateHeader {
    /// `keeper`'s header after `done` iterations of a run of `config` of `shape`.
    pub fn of(keeper: Keeper, done: usize, shape: Shape, config: &Config) -> Self {
        StateHeader {
            keeper,
            done,
            shape,
            seed: config.run().seed,
            units: config.run().task_order.len(),
        }
    }
}

/// Writes `states` (task, state) under `header` to `path` durably (complete or absent).
pub fn save_states<T>(
    path: &Path,
    header: StateHeader,
    states: &[(u32, &T)],
    encode: impl Fn(&T, &mut Writer),
) -> Result<(), StateError> {
    let mut w = Writer::default();
    w.raw(MAGIC);
    w.u32(VERSION);
    w.u8(header.keeper.code());
    w.u64(header.done as u64);
    for v in [header.shape.t, header.shape.dx, header.shape.du] {
        w.u64(v as u64);
    }
    w.u64(header.seed);
    w.u64(states.len() as u64);
    for (task, s) in states {
        w.u32(*task);
        encode(s, &mut w);
    }
    crate::durable::write_durably(path, &w.into_bytes()).map_err(|source| StateError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Reads the states `path` holds, checked against `header` (the worker, iterations done, shape,
/// seed and the tasks 0..units, in order, that the resumed run needs); `decode` reads one
/// state.
pub fn load_states<T>(
    path: &Path,
    header: StateHeader,
    mut decode: impl FnMut(&mut Reader<'_>) -> Result<T, CodecError>,
) -> Result<Vec<(u32, T)>, StateError> {
    let bytes = std::fs::read(path).map_err(|source| StateError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mismatch = |what, found: String, expected: String| StateError::Mismatch {
        path: path.to_path_buf(),
        what,
        found,
        expected,
    };
    if !bytes.starts_with(MAGIC) {
        return Err(mismatch(
            "first bytes",
            format!("{:?}", &bytes[..bytes.len().min(8)]),
            format!("{MAGIC:?} (an iteration state file)"),
        ));
    }
    let corrupt = |source| StateError::Corrupt {
        path: path.to_path_buf(),
        source,
    };
    let mut r = Reader::new(&bytes, MAGIC.len(), "this config's shapes");
    // Each header field read, then held against what the run needs.
    let fields = [
        (
            "format version",
            u64::from(r.u32("version").map_err(corrupt)?),
            u64::from(VERSION),
        ),
        (
            "worker code",
            u64::from(r.u8("worker").map_err(corrupt)?),
            u64::from(header.keeper.code()),
        ),
        (
            "iterations done",
            r.u64("iterations done").map_err(corrupt)?,
            header.done as u64,
        ),
        (
            "horizon T",
            r.u64("shape").map_err(corrupt)?,
            header.shape.t as u64,
        ),
        (
            "state dimension dX",
            r.u64("shape").map_err(corrupt)?,
            header.shape.dx as u64,
        ),
        (
            "action dimension dU",
            r.u64("shape").map_err(corrupt)?,
            header.shape.du as u64,
        ),
        ("run seed", r.u64("seed").map_err(corrupt)?, header.seed),
    ];
    if let Some((what, found, expected)) = fields.into_iter().find(|(_, f, e)| f != e) {
        let expected = match what {
            "worker code" => format!("{expected} ({})", header.keeper.prefix()),
            _ => expected.to_string(),
        };
        return Err(mismatch(what, found.to_string(), expected));
    }
    let count = r.len("count", 4).map_err(corrupt)?;
    if count != header.units {
        return Err(mismatch(
            "count of conditions",
            count.to_string(),
            format!("{} (run.task_order)", header.units),
        ));
    }
    let mut states = Vec::with_capacity(count);
    for m in 0..count {
        let task = r.u32("task").map_err(corrupt)?;
        if task as usize != m {
            return Err(mismatch("task", task.to_string(), m.to_string()));
        }
        states.push((task, decode(&mut r).map_err(corrupt)?));
    }
    r.finish().map_err(corrupt)?;
    Ok(states)
}

/// The learner's state file `path` loaded for a run of `config` whose network has the layer
/// `sizes`: refused unless it holds that network and this config's `[policy]` settings.
pub fn load_learner(
    path: &Path,
    config: &Config,
    sizes: &[usize],
) -> Result<PolicyLearner, StateError> {
    let refuse = |reason: String| StateError::Learner {
        path: path.to_path_buf(),
        reason,
    };
    PolicyLearner::load_for(path, sizes, config.policy()).map_err(|e| match e {
        // Its own text names the path again.
        crate::policy::PolicyError::Io { source, .. } => refuse(source.to_string()),
        e => refuse(e.to_string()),
    })
}

/// The last n ≤ `last` whose three files (every [`Keeper`]'s after n iterations) are all in
/// `dir`: where a resumed run can go on from, once `mdgps.csv` holds n whole iterations too.
pub fn latest_kept(dir: &Path, last: usize) -> Option<usize> {
    (1..=last)
        .rev()
        .find(|&n| Keeper::ALL.iter().all(|k| k.path(dir, n).is_file()))
}

/// The three states after `n` iterations in `dir` read back for a run of `config` (of `shape`
/// and network layer `sizes`) as its workers will read them, so that a file of another run or
/// a damaged one is refused before any worker starts.
pub fn check_states(
    dir: &Path,
    config: &Config,
    shape: Shape,
    sizes: &[usize],
    n: usize,
) -> Result<(), StateError> {
    let header = |keeper| StateHeader::of(keeper, n, shape, config);
    let path = Keeper::Optimiser.path(dir, n);
    load_states(&path, header(Keeper::Optimiser), |r| {
        ConditionState::decode(r, shape)
    })?;
    let options = config.dynamics().prior_options();
    let path = Keeper::Fitter.path(dir, n);
    load_states(&path, header(Keeper::Fitter), |r| {
        GmmPrior::decode(r, options, shape)
    })?;
    load_learner(&Keeper::Learner.path(dir, n), config, sizes)?;
    Ok(())
}

/// Removes `keeper`'s file of `done − 2` iterations from `dir` once that of `done` is written
/// (see the module docs); a file that is not there is fine.
pub fn remove_superseded(keeper: Keeper, dir: &Path, done: usize) {
    if let Some(old) = done.checked_sub(2) {
        let _ = std::fs::remove_file(keeper.path(dir, old));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(keeper: Keeper) -> StateHeader {
        StateHeader {
            keeper,
            done: 3,
            shape: Shape::new(5, 2, 1),
            seed: 7,
            units: 2,
        }
    }

    #[test]
    fn states_read_back_and_another_runs_file_is_refused_by_name() {
        let dir = std::env::temp_dir().join(format!("smtgps-state-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = Keeper::Optimiser.path(&dir, 3);
        assert!(path.ends_with("ilqr-after-iteration3.bin"));
        let states = [(0u32, &1.5f64), (1, &-2.0)];
        save_states(&path, header(Keeper::Optimiser), &states, |v, w| w.f64(*v)).unwrap();
        let back = load_states(&path, header(Keeper::Optimiser), |r| r.f64("v")).unwrap();
        assert_eq!(back, vec![(0, 1.5), (1, -2.0)]);
        // Another task set: refused by name, whether a task is missing or repeated.
        let three = StateHeader {
            units: 3,
            ..header(Keeper::Optimiser)
        };
        let e = load_states(&path, three, |r| r.f64("v")).unwrap_err();
        assert!(e.to_string().contains("count of conditions"), "{e}");
        let twice = [(0u32, &1.5f64), (0, &-2.0)];
        save_states(&path, header(Keeper::Optimiser), &twice, |v, w| w.f64(*v)).unwrap();
        let e = load_states(&path, header(Keeper::Optimiser), |r| r.f64("v")).unwrap_err();
        assert!(e.to_string().contains("task 0"), "{e}");
        save_states(&path, header(Keeper::Optimiser), &states, |v, w| w.f64(*v)).unwrap();

        for (other, what) in [
            (header(Keeper::Fitter), "worker code"),
            (
                StateHeader {
                    done: 4,
                    ..header(Keeper::Optimiser)
                },
                "iterations done",
            ),
            (
                StateHeader {
                    shape: Shape::new(5, 3, 1),
                    ..header(Keeper::Optimiser)
                },
                "state dimension dX",
            ),
            (
                StateHeader {
                    seed: 8,
                    ..header(Keeper::Optimiser)
                },
                "run seed",
            ),
        ] {
            let e = load_states(&path, other, |r| r.f64("v")).unwrap_err();
            let text = e.to_string();
            assert!(
                text.contains(what) && text.contains("ilqr-after-iteration3.bin"),
                "{text}"
            );
        }
        // A cut file names the field it ends in.
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 3]).unwrap();
        let e = load_states(&path, header(Keeper::Optimiser), |r| r.f64("v")).unwrap_err();
        assert!(matches!(e, StateError::Corrupt { .. }), "{e}");
        assert!(e.to_string().contains("field v"), "{e}");

        // The superseded file goes, the newer ones stay.
        let p1 = Keeper::Fitter.path(&dir, 1);
        std::fs::write(&p1, b"x").unwrap();
        std::fs::write(Keeper::Fitter.path(&dir, 2), b"x").unwrap();
        remove_superseded(Keeper::Fitter, &dir, 3);
        assert!(!p1.exists() && Keeper::Fitter.path(&dir, 2).exists());
        assert!(Keeper::Learner.owns("learner-after-iteration12.bin"));
        assert!(!Keeper::Learner.owns("learner-after-task4.bin"));
        assert!(!Keeper::Fitter.owns("fitter-after-iteration.bin"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
