//! Whether PROJ's work runs in parallel: the time a thread takes to read a CRS's WKT1 for the
//! first time (what a fresh thread's PROJ context pays), alone and with another thread doing
//! the same at once.
//!
//! ```sh
//! cargo run --release --example proj_threads [-- ROUNDS]
//! ```
//! Each round reads the WKT1 of EPSG:27700 (the British National Grid, as GDAL writes it into
//! a mosaic's VRT) on one fresh thread, then on two fresh threads side by side, and prints
//! each thread's milliseconds. If the two side by side each take about as long as both in
//! turn, PROJ's work is serialised (every context queries PROJ's one shared SQLite handle of
//! its database): why `detect` makes the zones file on the thread that already read the CRS
//! (`docs/PERFORMANCE.md` run X). Asserts nothing.

use std::time::Instant;

use gdal::spatial_ref::SpatialRef;

/// Milliseconds a fresh thread takes to read `wkt`.
fn first_read(wkt: &str) -> f64 {
    let t = Instant::now();
    SpatialRef::from_wkt(wkt).expect("the WKT reads");
    t.elapsed().as_secs_f64() * 1e3
}

/// Each of `n` fresh threads' [`first_read`] of `wkt`, started together.
fn side_by_side(wkt: &str, n: usize) -> Vec<f64> {
    std::thread::scope(|s| {
        let threads: Vec<_> = (0..n).map(|_| s.spawn(|| first_read(wkt))).collect();
        threads
            .into_iter()
            .map(|t| t.join().expect("a reading thread"))
            .collect()
    })
}

fn main() {
    let rounds: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(5);
    let wkt = SpatialRef::from_epsg(27700)
        .and_then(|s| s.to_wkt())
        .expect("EPSG:27700 from PROJ's database");
    for r in 1..=rounds {
        let alone = side_by_side(&wkt, 1);
        let two = side_by_side(&wkt, 2);
        println!(
            "round {r}: one thread {:.1} ms; two side by side {:.1} and {:.1} ms",
            alone[0], two[0], two[1]
        );
    }
}
