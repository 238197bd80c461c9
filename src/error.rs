//! The library's error type: each variant says whose fault it is, which decides the exit code.

use std::path::PathBuf;

use thiserror::Error;

use crate::algo::grid::GridError;
use crate::algo::params::ParamError;
use crate::algo::tile::DecodeError;

#[derive(Debug, Error)]
pub enum Error {
    /// A parameter out of range (exit 2).
    #[error(transparent)]
    Param(#[from] ParamError),
    /// A tile size that cannot work (exit 2).
    #[error(transparent)]
    Grid(#[from] GridError),
    /// Inputs or output location the run cannot use; the message says which and why (exit 2).
    #[error("{0}")]
    Input(String),
    /// A library underneath (GDAL, OGR) failed while running (exit 1). The source is boxed so
    /// that this type, shared by the core, names no I/O library: the GDAL layer builds it
    /// through `Error::gdal` (in `io`).
    #[error("{context}: {source}")]
    Library {
        context: String,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// The filesystem failed while running (exit 1).
    #[error("{context}: {source}")]
    Io {
        context: String,
        #[source]
        source: std::io::Error,
    },
    /// A scratch file did not read back as written (exit 1).
    #[error("scratch file {path} is unusable: {source}")]
    Scratch {
        path: PathBuf,
        #[source]
        source: DecodeError,
    },
    /// Something failed while running that is not the user's doing (exit 1).
    #[error("{0}")]
    Runtime(String),
    /// A worker thread went away (exit 1).
    #[error("internal error: {0}")]
    Internal(String),
    /// Stopped by a signal (SIGINT, SIGTERM): exit 128 + the signal, as shells report it.
    #[error("interrupted by signal {0}: stopped cleanly, nothing was published")]
    Interrupted(i32),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// 2 when the user can fix the command or the inputs, 1 for failures while running.
    pub fn exit_code(&self) -> i32 {
        match self {
            Error::Param(_) | Error::Grid(_) | Error::Input(_) => 2,
            Error::Interrupted(sig) => 128 + sig,
            _ => 1,
        }
    }
    pub fn io(context: impl Into<String>, source: std::io::Error) -> Self {
        Error::Io {
            context: context.into(),
            source,
        }
    }
}
