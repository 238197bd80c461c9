//! Progress on stderr: a bar per pass on a terminal, timestamped lines in a log (at the start,
//! at least every 10 s, and at the end of each pass), or nothing.

use std::io::IsTerminal;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};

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

/// What a pass counts in: tiles of so many pixels in all, or percent of a copy.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Unit {
    /// Processing tiles holding this many pixels together (for the Mpx/s rate).
    Tiles {
        pixels: u64,
    },
    Percent,
    /// Named steps of a command (e.g. `synth`: generate, write).
    Steps,
}

/// The counters a pass shares with its ticker thread.
struct Shared {
    name: &'static str,
    total: u64,
    unit: Unit,
    done: AtomicU64,
    start: Instant,
    /// When the last log line was printed, how many were, and the longest gap allowed.
    last_line: Mutex<Instant>,
    lines: AtomicU64,
    every: Duration,
    stop: AtomicBool,
}

impl Shared {
    /// `done/total tiles (p %), r Mpx/s, t s`.
    fn status(&self) -> String {
        let done = self.done.load(Ordering::Relaxed);
        let secs = self.start.elapsed().as_secs_f64();
        let share = done as f64 / self.total.max(1) as f64;
        match self.unit {
            Unit::Tiles { pixels } => format!(
                "{done}/{} tiles ({:.0} %), {:.1} Mpx/s, {secs:.1} s",
                self.total,
                100.0 * share,
                pixels as f64 * share / 1e6 / secs.max(1e-9)
            ),
            Unit::Percent => format!("{done} %, {secs:.1} s"),
            Unit::Steps => format!("{done}/{} steps, {secs:.1} s", self.total),
        }
    }
    fn line(&self, what: &str) {
        *self.last_line.lock().expect("progress lock") = Instant::now();
        self.lines.fetch_add(1, Ordering::Relaxed);
        eprintln!("{} {}: {what}", rfc3339(SystemTime::now()), self.name);
    }
}

/// Progress of one pass, shareable between threads.
pub struct Pass {
    shared: Arc<Shared>,
    bar: Option<ProgressBar>,
    ticker: Option<std::thread::JoinHandle<()>>,
}

/// Longest time without a progress line in a log.
const LINE_EVERY: Duration = Duration::from_secs(10);

impl Pass {
    pub fn start(mode: Mode, name: &'static str, total: u64, unit: Unit) -> Pass {
        Pass::start_every(mode, name, total, unit, LINE_EVERY)
    }

    /// [`Pass::start`] with log lines at least every `every`.
    fn start_every(
        mode: Mode,
        name: &'static str,
        total: u64,
        unit: Unit,
        every: Duration,
    ) -> Pass {
        let shared = Arc::new(Shared {
            name,
            total,
            unit,
            done: AtomicU64::new(0),
            start: Instant::now(),
            last_line: Mutex::new(Instant::now()),
            lines: AtomicU64::new(0),
            every,
            stop: AtomicBool::new(false),
        });
        let bar = (mode == Mode::Bar).then(|| {
            let units = match unit {
                Unit::Tiles { .. } => "{pos}/{len} tiles, {msg}",
                Unit::Percent => "{pos} %",
                Unit::Steps => "{pos}/{len} steps {msg}",
            };
            let b = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr());
            b.set_style(
                ProgressStyle::with_template(&format!(
                    "{{prefix:>10}} [{{bar:40}}] {units} ({{elapsed}}, eta {{eta}})"
                ))
                .expect("valid template")
                .progress_chars("=> "),
            );
            b.set_prefix(name);
            // The clock and the bar move even while a long tile is being computed.
            b.enable_steady_tick(Duration::from_millis(250));
            b
        });
        let ticker = (mode == Mode::Lines).then(|| {
            shared.line(&format!(
                "started, {total} {}",
                match unit {
                    Unit::Tiles { .. } => "tiles",
                    Unit::Percent => "%",
                    Unit::Steps => "steps",
                }
            ));
            let s = Arc::clone(&shared);
            std::thread::Builder::new()
                .name(format!("{name}-progress"))
                .spawn(move || {
                    while !s.stop.load(Ordering::Relaxed) {
                        std::thread::park_timeout((s.every / 20).max(Duration::from_millis(1)));
                        let quiet_for = s.last_line.lock().expect("progress lock").elapsed();
                        if quiet_for >= s.every && !s.stop.load(Ordering::Relaxed) {
                            s.line(&s.status());
                        }
                    }
                })
                .expect("spawn the progress ticker")
        });
        Pass {
            shared,
            bar,
            ticker,
        }
    }

    /// Says what the pass is doing now (a bar's message; a log line).
    pub fn step(&self, what: &str) {
        if let Some(b) = &self.bar {
            b.set_message(what.to_string());
        }
        if self.ticker.is_some() {
            self.shared.line(what);
        }
    }

    pub fn inc(&self, n: u64) {
        self.shared.done.fetch_add(n, Ordering::Relaxed);
        if let Some(b) = &self.bar {
            b.inc(n);
            if matches!(self.shared.unit, Unit::Tiles { .. }) {
                let st = self.shared.status();
                // "… tiles (p %), r Mpx/s, t s": the bar shows the rate.
                if let Some(rate) = st.split(", ").nth(1) {
                    b.set_message(rate.to_string());
                }
            }
        }
    }

    /// Ends the pass and returns its duration in seconds.
    pub fn finish(mut self) -> f64 {
        let secs = self.shared.start.elapsed().as_secs_f64();
        if let Some(b) = &self.bar {
            b.finish();
            // indicatif leaves the cursor after the finished bar; the next line starts fresh.
            eprintln!();
        }
        if let Some(t) = self.ticker.take() {
            self.shared.stop.store(true, Ordering::Relaxed);
            t.thread().unpark();
            let _ = t.join();
            self.shared.line(&format!("done, {}", self.shared.status()));
        }
        secs
    }
}

impl Drop for Pass {
    /// A pass abandoned by an error stops its ticker too.
    fn drop(&mut self) {
        if let Some(t) = self.ticker.take() {
            self.shared.stop.store(true, Ordering::Relaxed);
            t.thread().unpark();
            let _ = t.join();
        }
    }
}

/// `t` in UTC as RFC 3339 (`2026-12-15T05:31:04Z`), for log lines and the summary.
pub fn rfc3339(t: SystemTime) -> String {
    let secs = t
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs()) as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A pass in which nothing finishes still says where it is, again and again, and stops
    /// saying it when it ends. (Waits for the lines rather than timing them: the machine may
    /// be loaded.)
    #[test]
    fn a_log_gets_a_line_at_every_interval_even_when_no_tile_finishes() {
        let every = Duration::from_millis(20);
        let pass = Pass::start_every(Mode::Lines, "test", 3, Unit::Steps, every);
        let start = Instant::now();
        // The start line, then at least two more with no progress at all.
        while pass.shared.lines.load(Ordering::Relaxed) < 3 {
            assert!(
                start.elapsed() < Duration::from_secs(60),
                "no periodic lines"
            );
            std::thread::sleep(every);
        }
        assert_eq!(pass.shared.done.load(Ordering::Relaxed), 0);
        let shared = Arc::clone(&pass.shared);
        pass.finish();
        let after = shared.lines.load(Ordering::Relaxed);
        std::thread::sleep(every * 5);
        assert_eq!(
            shared.lines.load(Ordering::Relaxed),
            after,
            "no lines after the end"
        );
    }

    #[test]
    fn rfc3339_by_hand_matches_known_dates() {
        let at = |s: u64| rfc3339(std::time::UNIX_EPOCH + Duration::from_secs(s));
        assert_eq!(at(0), "1970-01-01T00:00:00Z");
        assert_eq!(at(951_782_400), "2000-02-29T00:00:00Z");
        assert_eq!(at(1_797_379_199), "2026-12-15T23:59:59Z");
    }
}
