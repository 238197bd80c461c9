//! Stopping cleanly on SIGINT or SIGTERM: the signal handler (installed by the binary) only
//! records the signal; the driver's threads, the COG copy's progress callback and `detect`
//! before publishing look at it and stop with [`Error::Interrupted`], so the work directory is
//! removed as on any error and every previous output stays as it was.

use std::sync::atomic::{AtomicI32, Ordering};

use crate::error::{Error, Result};

static SIGNAL: AtomicI32 = AtomicI32::new(0);

/// Records signal `sig` (async-signal-safe: one atomic store).
pub fn request(sig: i32) {
    SIGNAL.store(sig, Ordering::SeqCst);
}

/// The signal that asked the run to stop, if any.
pub fn requested() -> Option<i32> {
    match SIGNAL.load(Ordering::Relaxed) {
        0 => None,
        s => Some(s),
    }
}

/// `Err(Interrupted)` once a stop was requested.
pub fn check() -> Result<()> {
    match requested() {
        Some(sig) => Err(Error::Interrupted(sig)),
        None => Ok(()),
    }
}
