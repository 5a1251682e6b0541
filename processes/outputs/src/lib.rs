//! What a run leaves in its directory, written and read back: the results tables
//! (`results.md`, `results.csv`, `timings.md`), the retention matrix over them, the environment
//! steps per task and phase, the workers' own files, the hold test on the last checkpoint, an
//! MDGPS run's log, and the trained policy exported for Python.
//!
//! The supervisor writes these files; the experiments, `smtgps retention` and `smtgps export`
//! read them. No module here talks to a worker.
//!
//! - [`results`]: the rows of a run (local controller, global policy on each task so far) and
//!   their tables; [`retention`]: the retention matrix, ACC, BWT and the causes of failures.
//! - [`steps`]: environment steps per task and phase; [`files`]: the workers' files.
//! - [`hold`]: the hold test after the last task; [`mdgps_log`]: what an MDGPS run writes.
//! - [`export`]: the policy as a safetensors file for numpy and gymnasium.

pub mod export;
pub mod files;
pub mod hold;
pub mod mdgps_log;
pub mod results;
pub mod retention;
pub mod steps;
