//! The `landing-sites` command line: parses arguments, runs the command, and maps errors to
//! exit codes (0 success, 1 failure while running, 2 bad arguments or bad input, 128 + signal
//! when stopped by SIGINT/SIGTERM). The argument
//! types and what each command prints live in `cli`.

use std::process::ExitCode;

use clap::{CommandFactory, FromArgMatches};

mod cli;

/// GDAL's single-dash long options (`-co`, `-a_srs`), spelled as this parser takes them.
fn gdal_style(args: impl Iterator<Item = String>) -> Vec<String> {
    args.map(|a| match a.as_str() {
        "-co" => "--co".to_string(),
        "-a_srs" => "--a_srs".to_string(),
        _ => a,
    })
    .collect()
}

/// `--version`: this tool's, and the GDAL and PROJ it runs on.
fn version() -> &'static str {
    let gdal = gdal::version::version_info("RELEASE_NAME");
    // GDAL's build information holds lines such as PROJ_RUNTIME_VERSION=9.1.1.
    let info = gdal::version::version_info("BUILD_INFO");
    let proj = info
        .lines()
        .find_map(|l| l.strip_prefix("PROJ_RUNTIME_VERSION="))
        .unwrap_or("unknown")
        .to_string();
    let v = format!("{} (GDAL {gdal}, PROJ {proj})", env!("CARGO_PKG_VERSION"));
    Box::leak(v.into_boxed_str())
}

/// Tile buffers are allocated by reader threads and freed by compute threads; glibc's default
/// of one arena per thread then keeps freed memory in arenas nobody reuses. Two arenas keep
/// peak memory flat over long runs (measured in docs/PERFORMANCE.md).
fn limit_malloc_arenas() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets an allocator parameter; called before any thread starts.
    unsafe {
        libc::mallopt(libc::M_ARENA_MAX, 2);
    }
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    landing_sites::engine::set_memory_release(trim_heap);
}

/// Gives the pages of freed memory back to the system, those between live blocks included,
/// when there is enough of it to matter to peak memory: a small run's few MiB are left (the
/// trim walks every arena's chunks, and the pages it returns fault in again when reused; a
/// 3 Mpx rerun held 7–18 MiB free at its two trims, 4 ms of its CPU in `perf record`; a 9 Mpx
/// run 41–44 MiB).
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn trim_heap() {
    const WORTH_TRIMMING: usize = 32 << 20;
    // SAFETY: mallinfo2 only reads the allocator's counts; malloc_trim only releases free
    // memory the allocator holds; any thread may call either.
    unsafe {
        if libc::mallinfo2().fordblks >= WORTH_TRIMMING {
            libc::malloc_trim(0);
        }
    }
}

extern "C" fn on_signal(sig: libc::c_int) {
    landing_sites::engine::interrupt::request(sig);
}

/// SIGINT and SIGTERM stop the run cleanly (see `engine::interrupt`); a second one ends the
/// process at once (the handler is installed once, with SA_RESETHAND).
fn stop_cleanly_on_signals() {
    for sig in [libc::SIGINT, libc::SIGTERM] {
        // SAFETY: a zeroed sigaction is valid; the handler only stores to an atomic, which is
        // async-signal-safe; called before any thread starts.
        unsafe {
            let mut sa: libc::sigaction = std::mem::zeroed();
            sa.sa_sigaction = on_signal as *const () as usize;
            sa.sa_flags = libc::SA_RESETHAND;
            libc::sigaction(sig, &sa, std::ptr::null_mut());
        }
    }
}

/// `-v`: info lines, `-vv`: debug lines and GDAL's debug output; RFC 3339 UTC timestamps when
/// stderr is a log rather than a terminal (as the progress lines have).
fn init_logging(verbose: u8) {
    use std::io::{IsTerminal, Write};
    let level = match verbose {
        0 => log::LevelFilter::Warn,
        1 => log::LevelFilter::Info,
        _ => log::LevelFilter::Debug,
    };
    let terminal = std::io::stderr().is_terminal();
    env_logger::Builder::new()
        .filter_level(level)
        .format(move |buf, record| {
            let level = record.level().to_string().to_lowercase();
            if terminal {
                writeln!(buf, "{level}: {}", record.args())
            } else {
                let now = landing_sites::engine::progress::rfc3339(std::time::SystemTime::now());
                writeln!(buf, "{now} {level}: {}", record.args())
            }
        })
        .init();
    if verbose >= 2 {
        // GDAL emits its debug messages only with CPL_DEBUG; they reach the log through the
        // error handler (`detect::configure_gdal`).
        let _ = gdal::config::set_config_option("CPL_DEBUG", "ON");
    }
}

fn main() -> ExitCode {
    limit_malloc_arenas();
    stop_cleanly_on_signals();
    // clap exits with 2 on bad arguments, 0 for --help and --version.
    let matches = cli::Cli::command()
        .version(version())
        .get_matches_from(gdal_style(std::env::args()));
    let cli = match cli::Cli::from_arg_matches(&matches) {
        Ok(c) => c,
        Err(e) => e.exit(),
    };
    init_logging(cli.verbose);
    // A panic is a failure while running (exit 1), never a crash code: unwinding has removed
    // the work directory by the time it is caught (the panic message is printed by the hook).
    let result = std::panic::catch_unwind(|| cli::dispatch(cli.command));
    match result {
        Ok(Ok(())) => ExitCode::SUCCESS,
        Ok(Err(e)) => {
            // Each error's message already carries its cause.
            eprintln!("error: {e}");
            ExitCode::from(e.exit_code() as u8)
        }
        Err(_) => {
            eprintln!("error: internal error (a panic, reported above); nothing was published");
            ExitCode::from(1)
        }
    }
}
