//! The errors of `smtgps tap` and `smtgps mcap info`.

use thiserror::Error;

/// What stops a tap or an `mcap info`, naming the thing and the fix.
#[derive(Debug, Error)]
pub enum TapError {
    /// No process of the run is alive on this host.
    #[error(
        "no run named '{run}' is live on this host: see `smtgps list` (or start the tap with \
         --wait SECONDS before `smtgps run`)"
    )]
    NotLive {
        /// The run name.
        run: String,
    },
    /// Every tap slot of the run is taken.
    #[error(
        "run '{run}' already has {max} taps (live: {}); stop one of them first",
        .live.join(", ")
    )]
    TooManyTaps {
        /// The run name.
        run: String,
        /// The most taps a run's channels have room for.
        max: usize,
        /// The live taps.
        live: Vec<String>,
    },
    /// A `--channels` name that is not a channel.
    #[error("unknown channel '{name}': the channels are {}", .known.join(", "))]
    UnknownChannel {
        /// The name given.
        name: String,
        /// The channels there are.
        known: Vec<&'static str>,
    },
    /// A command-line value out of range.
    #[error("{0}")]
    Usage(String),
    /// The output file exists already.
    #[error("{path} exists: choose another output file (-o) or remove it first")]
    Exists {
        /// The file.
        path: String,
    },
    /// A channel failed.
    #[error("wire: {0}")]
    Wire(#[from] smtgps_wire::WireError),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// The MCAP library refused to write or read a file.
    #[error("{path}: MCAP: {source}")]
    Mcap {
        /// The file.
        path: String,
        /// Why.
        source: mcap::McapError,
    },
    /// A file is not an MCAP file.
    #[error("{path} is not an MCAP file ({why})")]
    NotMcap {
        /// The file.
        path: String,
        /// What is wrong with it.
        why: String,
    },
    /// A recorded message does not decode.
    #[error("a recorded message does not decode: {0}")]
    Decode(String),
    /// Ctrl-C before recording started.
    #[error("interrupted (Ctrl-C) {0}")]
    Interrupted(String),
    /// Ctrl-C could not be handled, or the writer thread died.
    #[error("{0}")]
    Internal(String),
}

impl TapError {
    /// An I/O error on `path`.
    pub fn io(path: impl std::fmt::Display, source: std::io::Error) -> Self {
        TapError::Io {
            path: path.to_string(),
            source,
        }
    }

    /// An MCAP error on `path`.
    pub fn mcap(path: impl std::fmt::Display, source: mcap::McapError) -> Self {
        TapError::Mcap {
            path: path.to_string(),
            source,
        }
    }
}
