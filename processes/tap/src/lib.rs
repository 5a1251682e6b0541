//! `smtgps tap` records a live run's channels into an MCAP file, in the spirit of
//! `ros2 bag record`; `smtgps mcap info` summarises such a file.
//!
//! - [`live`] — the tap itself: finds the run, subscribes, receives until the run ends or
//!   Ctrl-C ([`tap`], [`TapOptions`]).
//! - [`record`] — the MCAP writer ([`Recorder`], [`Record`]).
//! - [`encode`] / [`schema`] — the bytes of each message and the schema of each channel.
//! - [`stats`] — the counts (recorded, lost, rejected) of the summary line and the metadata.
//! - [`info`] — `smtgps mcap info`.
//! - [`error`] — [`TapError`].
//!
//! # The file
//!
//! One MCAP channel per recorded service, its topic the service name `smtgps/<run>/<channel>`,
//! with channel metadata `run`, `channel` and `payload` (`fixed` or `slice`). Chunks are
//! zstd-compressed (256 KiB uncompressed each, so a tap killed with SIGKILL loses at most the
//! open chunk, and everything before it stays readable; after Ctrl-C, SIGTERM or the run's end
//! the file is finished with its summary section). A message's log time and publish time are
//! both the time the tap received it, in ns since the Unix epoch: the wire messages carry no
//! time of their own (their header and stamp hold the schema version, the kind, the run epoch
//! and identity fields only). Its sequence is its index on its channel in the file.
//!
//! **Fixed-size messages** (`task`, `rollout-request`, `control`, `heartbeat`): message encoding
//! `json`, one JSON object per message with every struct field (stamp first) and, beside numeric
//! codes, their names (`phase_name`, `role_name`, …); schema encoding `jsonschema` (schema names
//! `smtgps.TaskAssignment`, `smtgps.RolloutRequest`, `smtgps.Control`, `smtgps.Heartbeat`).
//! The u64 `run_epoch` and `run_seed` are decimal strings (JavaScript numbers cannot hold them).
//!
//! **`[f64]` payloads** (`trajectory`, `dynamics`, `controller`, `policy`, `fisher`,
//! `policy-linearisation`): message encoding `smtgps-header-f64le`, the 72-byte wire
//! [`Header`](smtgps_wire::Header) then the payload, all little-endian:
//!
//! | offset | field | type |
//! |---|---|---|
//! | 0 | schema_version | u32 |
//! | 4 | kind | u32 |
//! | 8 | run_epoch | u64 |
//! | 16 | task | u32 |
//! | 20 | iteration | u32 |
//! | 24 | sample | u32 |
//! | 28 | t (T) | u32 |
//! | 32 | dx (dX) | u32 |
//! | 36 | du (dU) | u32 |
//! | 40 | status | u32 |
//! | 44 | flags | u32 |
//! | 48 | producer | u32 |
//! | 52 | condition | u32 |
//! | 56 | len | u64 |
//! | 64 | sent_unix_ns (the send time, ns since the Unix epoch) | u64 |
//! | 72 | payload | `len` × f64 |
//!
//! The payload's parts are laid end to end, each flat row-major (`processes/wire/src/layout.rs`):
//! trajectory xs (T, dX), us (T, dU), costs (T); controller and policy-linearisation gain
//! (T, dU, dX), bias (T, dU), covar, chol_covar, inv_covar (T, dU, dU each); dynamics fm
//! (T, dX, dX+dU), fv (T, dX), dynsig (T, dX, dX), x0mu (dX), x0sigma (dX, dX); policy and
//! fisher one vector of `len`. The schema (encoding `smtgps-layout-json`, names
//! `smtgps.Trajectory`, `smtgps.Controller`, …) is a JSON object saying the same: the header's
//! fields with type and offset, and the payload's parts with their shapes in terms of
//! `T`, `dX`, `dU`.
//!
//! **Metadata**: a record `smtgps.tap` written when the tap finishes: run, channels, run epochs,
//! start and end, why it stopped, and per channel the messages recorded, lost, rejected and the
//! times its queue was found full (see [`stats`] for what each count can and cannot tell).
//!
//! # Never slowing the job
//!
//! Every service is opened with safe overflow (`processes/wire/src/service.rs`): a publisher never
//! waits for a subscriber. When a tap's queue is full, iceoryx2 drops the oldest message *of
//! that tap's queue* and the send goes on; the publisher's data segment has room for every
//! subscriber's full queue and borrowed samples, so a loan never fails for want of a slow
//! subscriber; a notification to a listener whose socket is full is a warning (silenced), not
//! an error. The channels' limits leave room for [`MAX_TAPS`](smtgps_wire::MAX_TAPS)
//! taps. The test `a_tap_that_never_reads_neither_blocks_nor_fails_the_publisher` of [`live`]
//! checks it.

pub mod encode;
pub mod error;
pub mod info;
pub mod live;
pub mod record;
pub mod schema;
pub mod stats;

pub use error::TapError;
pub use info::{McapInfo, info_file};
pub use live::{TapOptions, parse_channels, tap};
pub use record::{Record, Recorder};
pub use stats::{StopReason, TapSummary};
