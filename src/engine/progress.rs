//! Progress on stderr: a bar per pass on a terminal, plain periodic lines in a log, or nothing.

use std::io::IsTerminal;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// How progress is shown.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    Quiet,
    Bar,
    Lines,
}

impl Mode {
    /// A bar when stderr is a terminal, lines otherwise, nothing when `quiet`.
    pub fn detect(quiet: bool) -> Mode {
        if quiet {
            Mode::Quiet
        } else if std::io::stderr().is_terminal() {
            Mode::Bar
        } else {
            Mode::Lines
        }
    }
}

/// Progress of one pass, shareable between threads.
pub struct Pass {
    name: &'static str,
    total: u64,
    done: AtomicU64,
    start: Instant,
    bar: Option<ProgressBar>,
    lines: Option<Mutex<Instant>>,
}

/// Interval between progress lines in a log.
const LINE_EVERY: Duration = Duration::from_secs(10);

impl Pass {
    pub fn start(mode: Mode, name: &'static str, total: u64) -> Pass {
        let bar = (mode == Mode::Bar).then(|| {
            let b = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr());
            b.set_style(
                ProgressStyle::with_template(
                    "{prefix:>9} [{bar:40}] {pos}/{len} {msg} ({elapsed}, eta {eta})",
                )
                .expect("valid template")
                .progress_chars("=> "),
            );
            b.set_prefix(name);
            b
        });
        let lines = (mode == Mode::Lines).then(|| {
            eprintln!("{name}: started, {total} steps");
            Mutex::new(Instant::now())
        });
        Pass {
            name,
            total,
            done: AtomicU64::new(0),
            start: Instant::now(),
            bar,
            lines,
        }
    }

    pub fn inc(&self, n: u64) {
        let done = self.done.fetch_add(n, Ordering::Relaxed) + n;
        if let Some(b) = &self.bar {
            b.inc(n);
        }
        if let Some(last) = &self.lines {
            let mut last = last.lock().expect("progress lock");
            if last.elapsed() >= LINE_EVERY {
                *last = Instant::now();
                eprintln!(
                    "{}: {done}/{} ({:.0} %), {:.1} s",
                    self.name,
                    self.total,
                    100.0 * done as f64 / self.total.max(1) as f64,
                    self.start.elapsed().as_secs_f64()
                );
            }
        }
    }

    /// Ends the pass and returns its duration in seconds.
    pub fn finish(self) -> f64 {
        let secs = self.start.elapsed().as_secs_f64();
        if let Some(b) = &self.bar {
            b.finish();
            // indicatif leaves the cursor after the finished bar; the next line starts fresh.
            eprintln!();
        }
        if self.lines.is_some() {
            eprintln!("{}: done, {secs:.1} s", self.name);
        }
        secs
    }
}
