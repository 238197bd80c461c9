//! The thread that does a run's PROJ work beside everything else, from the run's start.
//!
//! What PROJ costs a run is its database, not its arithmetic, and PROJ's work does not run in
//! parallel: every thread's context queries one shared SQLite handle (`docs/PERFORMANCE.md`
//! runs X and Y). On a nightly rerun of a small mosaic three such pieces sat on the run's
//! path, one after another: reading the mosaic's CRS (a WKT1: 17 ms of name look-ups on a
//! thread), the search for the transformation to WGS 84 that the touchdown points need (about
//! 40 ms, a process's first), and, on the COG's own new thread, the same name look-ups again
//! (20 ms: GDAL's COG driver reads back the GeoTIFF keys it wrote). The first is gone
//! (`io::crs`); this thread takes the other two off the path.
//!
//! Started before the inputs are read, it warms PROJ for the last run's CRS (kept in the
//! state: `io::crs::last_definition`), the most likely one: makes the transformation and drops
//! it (GDAL keeps it in its cache; the zones writer's own one is then a clone of it, made once
//! [`ProjThread::wait_transform`] returns), then reads a one-pixel GeoTIFF's keys in the CRS.
//! A run in another CRS has it warmed as soon as it is known. Then the thread runs the jobs it
//! is given: the COG, whose copy finds the look-ups done. One thread rather than two: the
//! transformation on a thread of its own beside the keys made neither sooner (the one SQLite
//! handle), and a rerun's end no earlier (run Y).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};

use crossbeam_channel::{Receiver, Sender};

use crate::error::{Error, Result};

type Job = Box<dyn FnOnce() + Send>;

/// Which CRS's transformation the thread is making, and whether it is made.
#[derive(Default)]
struct Transform {
    making: Option<(String, bool)>,
}

/// The PROJ thread, its queue of jobs, and the transformation it makes.
pub struct ProjThread {
    jobs: Option<Sender<Job>>,
    thread: Option<std::thread::JoinHandle<()>>,
    /// Set when dropped: what is still queued then (warming up) is skipped.
    done: Arc<AtomicBool>,
    transform: Arc<(Mutex<Transform>, Condvar)>,
    warmed: Mutex<Vec<String>>,
}

/// Sets the transformation of its CRS made when dropped: also when the making panicked or
/// never ran (nobody waits forever).
struct Made(Arc<(Mutex<Transform>, Condvar)>, String);

impl Drop for Made {
    fn drop(&mut self) {
        let (lock, changed) = &*self.0;
        let mut t = lock.lock().unwrap_or_else(|p| p.into_inner());
        if let Some((def, made)) = &mut t.making {
            *made |= *def == self.1;
        }
        changed.notify_all();
    }
}

impl ProjThread {
    /// Starts the PROJ thread (idle until given work).
    pub fn start() -> Result<ProjThread> {
        let (jobs, queue) = crossbeam_channel::unbounded::<Job>();
        let done = Arc::new(AtomicBool::new(false));
        let stop = Arc::clone(&done);
        let thread = std::thread::Builder::new()
            .name("proj".into())
            .spawn(move || {
                for job in queue {
                    if stop.load(Ordering::Relaxed) {
                        continue;
                    }
                    // A job that panics only loses its own result (its receiver says so).
                    let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(job));
                }
            })
            .map_err(|e| Error::Internal(format!("starting the PROJ thread: {e}")))?;
        Ok(ProjThread {
            jobs: Some(jobs),
            thread: Some(thread),
            done,
            transform: Arc::default(),
            warmed: Mutex::default(),
        })
    }

    /// Warms PROJ on the thread for the CRS `definition`, unless it was already: makes and
    /// drops the transformation to WGS 84 (when `transform`), then reads a one-pixel
    /// GeoTIFF's keys in it. Returns at once; the work is queued.
    pub fn warm(&self, definition: &str, transform: bool) {
        let def = definition.to_string();
        let make = move || crate::io::vector::cache_wgs84_transform(&def);
        self.warm_by(definition, transform.then_some(make));
    }

    /// [`ProjThread::warm`] with the transformation made by `make`.
    fn warm_by(&self, definition: &str, make: Option<impl FnOnce() + Send + 'static>) {
        {
            let mut warmed = self.warmed.lock().unwrap_or_else(|p| p.into_inner());
            if warmed.iter().any(|d| d == definition) {
                return;
            }
            warmed.push(definition.to_string());
        }
        if let Some(make) = make {
            self.transform
                .0
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .making = Some((definition.to_string(), false));
            let made = Made(Arc::clone(&self.transform), definition.to_string());
            self.send(Box::new(move || {
                crate::io::capturing(make);
                drop(made);
            }));
        }
        let def = definition.to_string();
        self.send(Box::new(move || {
            crate::io::capturing(|| crate::io::cog::read_keys_in(&def));
        }));
    }

    /// Waits until the transformation to WGS 84 of the CRS `definition` is in GDAL's cache,
    /// when this thread is making it; returns at once otherwise.
    pub fn wait_transform(&self, definition: &str) {
        let (lock, changed) = &*self.transform;
        let mut t = lock.lock().unwrap_or_else(|p| p.into_inner());
        while matches!(&t.making, Some((d, false)) if d == definition) {
            t = changed.wait(t).unwrap_or_else(|p| p.into_inner());
        }
    }

    /// Runs `job` on the thread after what is queued; its result comes back through the
    /// receiver (which gets nothing if the job panicked).
    pub fn run<T: Send + 'static>(&self, job: impl FnOnce() -> T + Send + 'static) -> Receiver<T> {
        let (done, result) = crossbeam_channel::bounded(1);
        self.send(Box::new(move || {
            let _ = done.send(job());
        }));
        result
    }

    fn send(&self, job: Job) {
        // The thread only stops when dropped; if it died, the job's result never comes and
        // its receiver says so.
        if let Some(jobs) = &self.jobs {
            let _ = jobs.send(job);
        }
    }
}

impl Drop for ProjThread {
    /// Skips what is still queued and waits for the job at work: PROJ must not be in use when
    /// the process exits.
    fn drop(&mut self) {
        self.done.store(true, Ordering::Relaxed);
        drop(self.jobs.take());
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jobs_run_on_the_thread_in_turn_and_their_results_come_back() {
        let p = ProjThread::start().unwrap();
        let here = std::thread::current().id();
        let a = p.run(move || {
            (
                std::thread::current().id() != here,
                std::thread::current().name().map(String::from),
            )
        });
        let b = p.run(|| 7);
        assert_eq!(a.recv().unwrap(), (true, Some("proj".to_string())));
        assert_eq!(b.recv().unwrap(), 7);
        // A job that panics sends nothing; later jobs still run.
        let c = p.run(|| -> u8 { panic!("no") });
        assert!(c.recv().is_err());
        assert_eq!(p.run(|| 8).recv().unwrap(), 8);
    }

    /// A transformation made only once the test lets it go (`go`), and the flag it sets.
    fn held_up() -> (impl FnOnce() + Send, Arc<AtomicBool>, Sender<()>) {
        let (go, gate) = crossbeam_channel::bounded::<()>(0);
        let made = Arc::new(AtomicBool::new(false));
        let m = Arc::clone(&made);
        let make = move || {
            let _ = gate.recv();
            m.store(true, Ordering::SeqCst);
        };
        (make, made, go)
    }

    /// `wait_transform(definition)` returns only after `made` is set, `go` being sent a while
    /// after it began waiting.
    fn waits_until_made(p: &ProjThread, definition: &str, go: Sender<()>, made: &AtomicBool) {
        std::thread::scope(|s| {
            s.spawn(move || {
                std::thread::sleep(std::time::Duration::from_millis(50));
                go.send(()).unwrap();
            });
            p.wait_transform(definition);
            assert!(
                made.load(Ordering::SeqCst),
                "returned before the transformation was made"
            );
        });
    }

    #[test]
    fn the_transformation_is_waited_for_only_while_it_is_being_made() {
        let p = ProjThread::start().unwrap();
        // Nothing made: no wait.
        p.wait_transform("EPSG:27700");
        // A transformation held up until the test lets it go: waited for under its own CRS
        // only, and until it is made.
        let (make, made, go) = held_up();
        p.warm_by("EPSG:27700", Some(make));
        p.wait_transform("EPSG:4326");
        assert!(!made.load(Ordering::SeqCst));
        waits_until_made(&p, "EPSG:27700", go, &made);
        // Warming the same CRS again makes nothing and waits for nothing.
        p.warm_by("EPSG:27700", Some(|| panic!("made twice")));
        p.wait_transform("EPSG:27700");
    }

    #[test]
    fn dropped_it_finishes_the_job_at_work_and_skips_the_queued_ones() {
        let p = ProjThread::start().unwrap();
        let (go, gate) = crossbeam_channel::bounded::<()>(0);
        let (ran, skipped) = (
            Arc::new(AtomicBool::new(false)),
            Arc::new(AtomicBool::new(true)),
        );
        let (r, s) = (Arc::clone(&ran), Arc::clone(&skipped));
        let (at_work, working) = crossbeam_channel::bounded::<()>(1);
        let _at_work = p.run(move || {
            at_work.send(()).unwrap();
            let _ = gate.recv();
            r.store(true, Ordering::SeqCst);
        });
        let _queued = p.run(move || s.store(false, Ordering::SeqCst));
        working.recv().unwrap();
        // The job at work is let go once the drop has begun.
        let dropping = Arc::clone(&p.done);
        std::thread::scope(|sc| {
            sc.spawn(move || {
                while !dropping.load(Ordering::SeqCst) {
                    std::thread::sleep(std::time::Duration::from_millis(1));
                }
                go.send(()).unwrap();
            });
            drop(p);
        });
        assert!(ran.load(Ordering::SeqCst), "the job at work finished");
        assert!(skipped.load(Ordering::SeqCst), "the queued job was skipped");
    }

    #[test]
    fn the_transformation_waited_for_is_the_one_of_the_crs_asked_for() {
        let p = ProjThread::start().unwrap();
        let (make, made, go) = held_up();
        // The last run's CRS first, then this run's, both queued behind a job: the first one
        // made says nothing of the second.
        let (hold, held) = crossbeam_channel::bounded::<()>(0);
        let _held = p.run(move || held.recv());
        p.warm_by("EPSG:27700", Some(|| {}));
        p.warm_by("EPSG:32630", Some(make));
        hold.send(()).unwrap();
        waits_until_made(&p, "EPSG:32630", go, &made);
    }

    #[test]
    fn a_transformation_that_panics_is_not_waited_for_forever() {
        let p = ProjThread::start().unwrap();
        p.warm_by("EPSG:27700", Some(|| panic!("no transformation")));
        p.wait_transform("EPSG:27700");
    }
}
