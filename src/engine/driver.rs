//! The one tiled driver, in the spirit of gdaldem's `pfnAlg` + `pData`: a pass is a *kernel*
//! (what one tile becomes) and a *sink* (what the calling thread does with each result, e.g.
//! stitching or writing); the driver owns the threads, the channels, the order results are
//! delivered in, the first error and the progress bar.
//!
//! ```text
//! feeders (optional threads: readers) ─▶ bounded ─▶ workers (rayon, one job each, own state)
//!                                                     └─▶ bounded ─▶ sink (calling thread)
//! ```
//! Every channel is bounded, so a few tiles per thread are in memory whatever the raster size.
//! Each worker opens its own state once (its readers: GDAL datasets are not shared between
//! threads). A worker's panic becomes an error like any other: the first error stops everyone,
//! and the sink, which waits on its channel, sees it close when the last worker is gone.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;

use crossbeam_channel::{bounded, unbounded, Receiver};

use crate::engine::config::Threads;
use crate::engine::progress::{Mode, Pass, Unit};
use crate::error::{Error, Result};

/// The error for a panic of `what` (a thread's, or caught), with the panic's message.
pub fn panicked(what: &str, panic: &(dyn std::any::Any + Send)) -> Error {
    let msg = panic
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown cause".to_string());
    Error::Internal(format!("{what} panicked: {msg}"))
}

/// The first error of any thread of a pass, and a flag that tells the others to stop.
#[derive(Default)]
pub struct Failure {
    stop: AtomicBool,
    first: Mutex<Option<Error>>,
}

impl Failure {
    /// Whether some thread failed (feeders check it between tiles).
    pub fn stopped(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }
    fn stop(&self) {
        self.stop.store(true, Ordering::Relaxed);
    }
    /// Records `r`'s error, if any, and tells everyone to stop.
    pub fn record(&self, r: Result<()>) {
        if let Err(e) = r {
            self.stop();
            self.first
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .get_or_insert(e);
        }
    }
    /// Runs `f`, turning a panic into an error.
    pub fn guard<T>(&self, what: &str, f: impl FnOnce() -> Result<T>) -> Result<T> {
        catch_unwind(AssertUnwindSafe(f)).unwrap_or_else(|panic| Err(panicked(what, &*panic)))
    }
    fn take(&self) -> Result<()> {
        match self.first.lock().unwrap_or_else(|p| p.into_inner()).take() {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }
}

/// A thread that produces a pass's items (a reader), run beside the workers.
pub type Feeder<'a> = Box<dyn FnOnce(&Failure) -> Result<()> + Send + 'a>;

/// How a pass is shown and how many results it expects.
#[derive(Debug, Clone, Copy)]
pub struct Progress {
    pub mode: Mode,
    pub name: &'static str,
    pub total: u64,
    /// Pixels of all the pass's tiles (for the rate shown).
    pub pixels: u64,
}

impl Progress {
    fn pass(&self) -> Pass {
        Pass::start(
            self.mode,
            self.name,
            self.total,
            Unit::Tiles {
                pixels: self.pixels,
            },
        )
    }
}

/// Runs `kernel` on every item of `items` on `threads` workers, each with the state `open`
/// gives it, while `feeders` (which fill `items`) run on threads of their own; `sink` receives
/// every result on the calling thread, in the order they finish. Returns the pass's seconds.
///
/// `items` must be fed only by `feeders` (or be filled and closed before): the pass ends when
/// every sender is gone and every item is done, or at the first error.
pub fn drive<In, Out, W>(
    threads: Threads,
    progress: Progress,
    items: Receiver<In>,
    feeders: Vec<Feeder<'_>>,
    open: &(dyn Fn() -> Result<W> + Sync),
    kernel: &(dyn Fn(&mut W, In) -> Result<Out> + Sync),
    sink: &mut dyn FnMut(Out) -> Result<()>,
) -> Result<f64>
where
    In: Send,
    Out: Send,
{
    let threads = threads.get();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("compute-{i}"))
        .build()
        .map_err(|e| Error::Internal(format!("thread pool: {e}")))?;
    let bar = progress.pass();
    let failure = Failure::default();
    let failure = &failure;
    std::thread::scope(|s| {
        for (i, feed) in feeders.into_iter().enumerate() {
            std::thread::Builder::new()
                .name(format!("{}-feed-{i}", progress.name))
                .spawn_scoped(s, move || {
                    failure.record(failure.guard("a reader", || feed(failure)))
                })
                .expect("spawn a feeder thread");
        }
        let (out_tx, out_rx) = bounded::<Out>(threads);
        let pool = &pool;
        s.spawn(move || {
            // One long job per pool thread, each blocking on the channel: idle workers sleep
            // in `recv` instead of spinning for work (`par_bridge` cost the readers ~10 % of
            // the CPU on two cores).
            pool.scope(|sc| {
                for _ in 0..threads {
                    let (items, out_tx) = (items.clone(), out_tx.clone());
                    sc.spawn(move |_| {
                        failure.record(failure.guard("a worker", || {
                            let mut state = open()?;
                            for item in items.iter() {
                                if failure.stopped() {
                                    break;
                                }
                                crate::engine::interrupt::check()?;
                                let out = kernel(&mut state, item)?;
                                if out_tx.send(out).is_err() {
                                    break;
                                }
                            }
                            Ok(())
                        }))
                    });
                }
            });
            // Here every worker is gone: their senders are dropped, the sink's loop ends.
        });
        // The workers hold the only receivers of `items`: once they are gone, feeders' sends
        // fail and they stop. The sink waits on its channel; no polling.
        for out in &out_rx {
            if failure.stopped() {
                break;
            }
            match sink(out) {
                Ok(()) => bar.inc(1),
                Err(e) => {
                    failure.record(Err(e));
                    break;
                }
            }
        }
        drop(out_rx); // unblocks workers waiting to send after a failure
    });
    failure.take()?;
    Ok(bar.finish())
}

/// Runs `kernel` on each tile index of `tiles`, [`drive`]-style. With one thread everything
/// runs in turn on the calling thread (so `--threads 1` uses one core). With `in_order`, the
/// sink receives results in the order of `tiles` whatever order they finish in (results wait
/// in a reorder buffer: use it for small, per-tile records that must be numbered in a fixed
/// order, not for pixels).
pub fn drive_tiles<Out, W>(
    threads: Threads,
    progress: Progress,
    tiles: &[usize],
    in_order: bool,
    open: &(dyn Fn() -> Result<W> + Sync),
    kernel: &(dyn Fn(&mut W, usize) -> Result<Out> + Sync),
    sink: &mut dyn FnMut(Out) -> Result<()>,
) -> Result<f64>
where
    Out: Send,
{
    let progress = Progress {
        total: tiles.len() as u64,
        ..progress
    };
    if threads.get() == 1 {
        let bar = progress.pass();
        let failure = Failure::default();
        failure.guard("the tile loop", || {
            let mut state = open()?;
            for &index in tiles {
                crate::engine::interrupt::check()?;
                sink(kernel(&mut state, index)?)?;
                bar.inc(1);
            }
            Ok(())
        })?;
        return Ok(bar.finish());
    }
    let (tx, rx) = unbounded();
    for item in tiles.iter().copied().enumerate() {
        tx.send(item).expect("receiver alive");
    }
    drop(tx);
    let kernel = |state: &mut W, (pos, index): (usize, usize)| Ok((pos, kernel(state, index)?));
    if !in_order {
        return drive(
            threads,
            progress,
            rx,
            vec![],
            open,
            &kernel,
            &mut |(_, out)| sink(out),
        );
    }
    let mut next = 0usize;
    let mut waiting = std::collections::BTreeMap::new();
    drive(threads, progress, rx, vec![], open, &kernel, &mut |(
        pos,
        out,
    )| {
        waiting.insert(pos, out);
        while let Some(out) = waiting.remove(&next) {
            sink(out)?;
            next += 1;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn quiet(name: &'static str) -> Progress {
        Progress {
            mode: Mode::Quiet,
            name,
            total: 0,
            pixels: 0,
        }
    }

    #[test]
    fn ordered_delivery_is_sequential_for_any_thread_count() {
        let tiles: Vec<usize> = (0..200).rev().collect();
        for t in [1, 2, 3, 8] {
            let mut got = Vec::new();
            drive_tiles(
                Threads::new(t).unwrap(),
                quiet("t"),
                &tiles,
                true,
                &|| Ok(()),
                &|_, i| {
                    // Uneven work so tiles finish out of order.
                    std::thread::sleep(std::time::Duration::from_micros((i % 7) as u64 * 50));
                    Ok(i * 10)
                },
                &mut |v| {
                    got.push(v);
                    Ok(())
                },
            )
            .unwrap();
            let want: Vec<usize> = tiles.iter().map(|i| i * 10).collect();
            assert_eq!(got, want, "threads {t}");
        }
    }

    #[test]
    fn a_panic_is_an_error_and_nothing_hangs() {
        for t in [1, 2, 4] {
            let tiles: Vec<usize> = (0..50).collect();
            let r = drive_tiles(
                Threads::new(t).unwrap(),
                quiet("t"),
                &tiles,
                false,
                &|| Ok(()),
                &|_, i| {
                    if i == 17 {
                        panic!("tile seventeen");
                    }
                    Ok(i)
                },
                &mut |_| Ok(()),
            );
            let e = r.unwrap_err().to_string();
            assert!(
                e.contains("panicked") && e.contains("tile seventeen"),
                "{e}"
            );
        }
    }

    #[test]
    fn first_error_stops_the_pass_and_sink_errors_count() {
        let tiles: Vec<usize> = (0..1000).collect();
        let r = drive_tiles(
            Threads::new(2).unwrap(),
            quiet("t"),
            &tiles,
            false,
            &|| Ok(()),
            &|_, i| Ok(i),
            &mut |i| {
                if i == 5 {
                    Err(Error::Runtime("sink failed".into()))
                } else {
                    Ok(())
                }
            },
        );
        assert_eq!(r.unwrap_err().to_string(), "sink failed");
        // A feeder's error and panic end the pass too.
        for panics in [false, true] {
            let (tx, rx) = bounded::<usize>(1);
            let feed: Feeder = Box::new(move |_| {
                tx.send(1).ok();
                if panics {
                    panic!("reader broke");
                }
                Err(Error::Runtime("reader failed".into()))
            });
            let r = drive(
                Threads::new(2).unwrap(),
                quiet("t"),
                rx,
                vec![feed],
                &|| Ok(()),
                &|_, i: usize| Ok(i),
                &mut |_| Ok(()),
            );
            let e = r.unwrap_err().to_string();
            assert!(e.contains("reader"), "{e}");
        }
    }

    #[test]
    fn every_worker_opens_its_own_state() {
        let opened = std::sync::atomic::AtomicUsize::new(0);
        let tiles: Vec<usize> = (0..64).collect();
        let mut sum = 0;
        drive_tiles(
            Threads::new(3).unwrap(),
            quiet("t"),
            &tiles,
            false,
            &|| {
                opened.fetch_add(1, Ordering::Relaxed);
                Ok(0usize)
            },
            &|seen, i| {
                *seen += 1;
                Ok(i)
            },
            &mut |i| {
                sum += i;
                Ok(())
            },
        )
        .unwrap();
        assert_eq!(sum, (0..64).sum::<usize>());
        assert_eq!(opened.load(Ordering::Relaxed), 3);
    }
}
