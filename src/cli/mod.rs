//! Command-line front end: clap arguments, thread pool, logging level, progress, exit codes.

mod args;
mod commands;
mod limits;
mod progress;

use std::process::ExitCode;

use clap::Parser;

pub use args::Cli;

/// Exit code for bad input, failed validation and unimplemented subcommands.
pub const EXIT_FAILURE: u8 = 2;

/// Parses the command line, runs the subcommand and maps errors to exit code 2.
pub fn main() -> ExitCode {
    restore_sigpipe();
    handle_interrupts();
    // Paths go into the reports (report.json, demo.json, check --json) as text: a path that
    // is not UTF-8 is refused before any work, not after it when the report is written.
    if let Some(bad) = std::env::args_os().skip(1).find(|a| a.to_str().is_none()) {
        eprintln!(
            "error: {}: not valid UTF-8 (pvfusion writes the paths it is given into its \
             reports as text; rename the file or folder)",
            bad.to_string_lossy()
        );
        return ExitCode::from(EXIT_FAILURE);
    }
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            // clap prints help/version to stdout with exit 0; usage errors go to stderr as
            // one line, like every other error.
            if !e.use_stderr() {
                let _ = e.print();
                return ExitCode::SUCCESS;
            }
            eprintln!("{}", usage_error_line(&e.to_string()));
            return ExitCode::from(EXIT_FAILURE);
        }
    };
    let wanted = cli.global.threads.map(usize::from).unwrap_or_else(|| {
        std::env::var("RAYON_NUM_THREADS")
            .ok()
            .and_then(|v| v.parse::<usize>().ok())
            .filter(|&n| n > 0)
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
    });
    let mut threads = cli.global.threads.map(usize::from);
    // Only the bundle adjustment and the covariance use faer's matrix product.
    let uses_gemm = matches!(
        cli.command,
        args::Command::Reconstruct(_) | args::Command::Demo(_)
    );
    if let (true, Some(limit), Some(per)) = (
        uses_gemm,
        limits::address_space_limit(),
        limits::gemm_reservation_per_thread(),
    ) {
        match limits::threads_under_limit(wanted, limit, per) {
            Ok(t) if t < wanted => {
                if !cli.global.quiet {
                    eprintln!(
                        "warning: {t} thread(s) instead of {wanted}: under the address-space \
                         limit (ulimit -v) of {:.2} GB each thread's linear algebra reserves \
                         {:.2} GB (results do not depend on the thread count)",
                        limit as f64 / 1e9,
                        per as f64 / 1e9
                    );
                }
                threads = Some(t);
            }
            Ok(_) => {}
            Err(msg) => {
                eprintln!("error: {msg}");
                return ExitCode::from(EXIT_FAILURE);
            }
        }
    }
    if let Some(n) = threads {
        if let Err(e) = rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()
        {
            eprintln!("error: cannot set up {n} threads: {e}");
            return ExitCode::from(EXIT_FAILURE);
        }
    }
    match commands::run(&cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", one_line(&e));
            ExitCode::from(EXIT_FAILURE)
        }
    }
}

/// A closed stdout (`pvfusion … | head -1`) ends the process by SIGPIPE, as for other Unix
/// tools, instead of a panic of `println!` on the broken pipe (Rust ignores SIGPIPE by
/// default). Outputs are staged and committed before the final lines are printed, so a
/// process ended this way leaves no half-written output.
fn restore_sigpipe() {
    #[cfg(unix)]
    // SAFETY: called first thing in `main`, before any other thread exists; SIG_DFL is a
    // valid disposition for SIGPIPE.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

/// Ctrl-C, SIGTERM and SIGHUP end the run as before — the process dies by the signal, so a
/// shell stops a loop and systemd sees a signal, as for other tools — but first remove its
/// temporary files and staging folders (`io::atomic::remove_pending`, which lets a commit in
/// progress finish) and print one `error: interrupted` line. The signals are blocked in every
/// thread and taken by one waiting thread (`sigwait`), so the cleanup runs as ordinary code,
/// not in a signal handler. A signal the parent set to be ignored (`nohup`, `cmd &` in a
/// script, `trap '' INT`) is left alone and stays ignored. A second signal during the cleanup
/// ends the process at once.
fn handle_interrupts() {
    #[cfg(unix)]
    // SAFETY: called in `main` before any other thread exists, so the blocked mask is
    // inherited by every thread spawned later (rayon's included); every sigset and sigaction
    // is zero-initialised and filled by the libc calls before use; sigwait, raise and _exit
    // are sound from an ordinary thread.
    unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        let mut any = false;
        for sig in [libc::SIGINT, libc::SIGTERM, libc::SIGHUP] {
            // Blocked, an ignored signal would still be queued and taken by sigwait.
            let mut old: libc::sigaction = std::mem::zeroed();
            if libc::sigaction(sig, std::ptr::null(), &mut old) == 0
                && old.sa_sigaction == libc::SIG_IGN
            {
                continue;
            }
            libc::sigaddset(&mut set, sig);
            any = true;
        }
        if !any || libc::pthread_sigmask(libc::SIG_BLOCK, &set, std::ptr::null_mut()) != 0 {
            return;
        }
        let waiter = std::thread::Builder::new()
            .name("interrupts".into())
            .spawn(move || {
                let mut sig: libc::c_int = 0;
                if libc::sigwait(&set, &mut sig) != 0 {
                    return;
                }
                let _ = std::thread::Builder::new().spawn(move || {
                    let mut again: libc::c_int = 0;
                    if libc::sigwait(&set, &mut again) == 0 {
                        die_by(again);
                    }
                });
                pvfusion::io::atomic::remove_pending();
                // stderr may be gone (a closed terminal gives EIO): never panic here, the
                // registry stays locked and the process must still end.
                use std::io::Write;
                let _ = writeln!(std::io::stderr(), "error: interrupted");
                die_by(sig);
            });
        if waiter.is_err() {
            // Without the waiting thread the signals would be ignored: restore them.
            libc::pthread_sigmask(libc::SIG_UNBLOCK, &set, std::ptr::null_mut());
        }
    }
}

/// Ends the process by `sig` with its default action (restored, and unblocked in this
/// thread), or with exit code 128 + `sig` should the process survive that.
///
/// # Safety
/// Called only on the way out: no destructor runs.
#[cfg(unix)]
unsafe fn die_by(sig: libc::c_int) -> ! {
    libc::signal(sig, libc::SIG_DFL);
    let mut one: libc::sigset_t = std::mem::zeroed();
    libc::sigemptyset(&mut one);
    libc::sigaddset(&mut one, sig);
    libc::pthread_sigmask(libc::SIG_UNBLOCK, &one, std::ptr::null_mut());
    libc::raise(sig);
    libc::_exit(128 + sig)
}

/// clap's usage error on one line: its first paragraph (the message and, for missing
/// arguments, their names) and its `tip:` lines, joined, then a pointer to `--help`.
pub fn usage_error_line(rendered: &str) -> String {
    let mut parts: Vec<&str> = rendered
        .lines()
        .take_while(|l| !l.trim().is_empty())
        .map(str::trim)
        .collect();
    parts.extend(
        rendered
            .lines()
            .map(str::trim)
            .filter(|l| l.starts_with("tip:"))
            .map(|l| {
                // clap's "use '-- -1'" would make the value a positional argument; an
                // option's negative value is written `--option=-1`.
                if l.contains("as a value, use '-- ") {
                    "tip: to give an option a negative value, write it as --option=-1 (a \
                     negative positional argument goes after --)"
                } else {
                    l
                }
            }),
    );
    let mut msg = parts.join(" ");
    if !msg.starts_with("error:") {
        msg = format!("error: {msg}");
    }
    format!("{msg} (see --help)")
}

/// The error and its causes on one line, joined with ": ". A cause whose text the message
/// already contains (library errors embed their source's text) is not repeated.
pub fn one_line(e: &anyhow::Error) -> String {
    let mut msg = e.to_string();
    for cause in e.chain().skip(1) {
        let t = cause.to_string();
        if !msg.contains(&t) {
            msg.push_str(": ");
            msg.push_str(&t);
        }
    }
    printable(&msg.split_whitespace().collect::<Vec<_>>().join(" "))
}

/// Longest error line printed whole; a longer one (a 50 MB CSV field echoed in a message)
/// keeps its first and last part.
const MAX_ERROR_CHARS: usize = 2000;

/// `msg` safe for a terminal: control characters (an ANSI escape, NUL, …, from the data a
/// message quotes) as `\u{1b}` escapes, and at most [`MAX_ERROR_CHARS`] characters, the
/// middle left out with a note of how much.
pub fn printable(msg: &str) -> String {
    let escaped: String = msg
        .chars()
        .flat_map(|c| {
            if c.is_control() {
                c.escape_unicode().collect::<Vec<_>>()
            } else {
                vec![c]
            }
        })
        .collect();
    let n = escaped.chars().count();
    if n <= MAX_ERROR_CHARS {
        return escaped;
    }
    let (head, tail) = (MAX_ERROR_CHARS * 3 / 4, MAX_ERROR_CHARS / 4);
    let first: String = escaped.chars().take(head).collect();
    let last: String = escaped.chars().skip(n - tail).collect();
    format!(
        "{first} … ({} characters left out) … {last}",
        n - head - tail
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_line_drops_repeated_causes_and_newlines() {
        let io = std::io::Error::other("disk on fire");
        let e = anyhow::Error::new(io).context("f.bin: disk on fire");
        assert_eq!(one_line(&e), "f.bin: disk on fire");
        let e = anyhow::anyhow!("first\nsecond").context("outer");
        assert_eq!(one_line(&e), "outer: first second");
    }
    use clap::CommandFactory;

    #[test]
    fn error_lines_escape_control_characters_and_stay_short() {
        let e = anyhow::anyhow!("data.csv:3: `filename`: `\u{1b}[2J\u{0}x`");
        let line = one_line(&e);
        assert_eq!(line, "data.csv:3: `filename`: `\\u{1b}[2J\\u{0}x`");
        assert!(!line.chars().any(char::is_control));
        let long = format!("f.csv:1: `x`: {}", "é".repeat(50_000));
        let line = one_line(&anyhow::anyhow!(long));
        assert!(
            line.chars().count() < MAX_ERROR_CHARS + 60,
            "{}",
            line.len()
        );
        assert!(line.starts_with("f.csv:1: `x`: éé") && line.ends_with("éé"));
        assert!(line.contains("characters left out"));
        assert_eq!(printable("short"), "short");
    }

    #[test]
    fn usage_errors_fit_on_one_line() {
        let e = Cli::try_parse_from(["pvfusion", "reconstruct", "some/dir"]).unwrap_err();
        let line = usage_error_line(&e.to_string());
        assert_eq!(line.lines().count(), 1, "{line}");
        assert!(
            line.starts_with("error: ") && line.contains("--out"),
            "{line}"
        );
        let e = Cli::try_parse_from(["pvfusion", "check", "d", "--jsn"]).unwrap_err();
        let line = usage_error_line(&e.to_string());
        assert!(
            line.contains("--jsn") && line.contains("tip:") && line.contains("--json"),
            "{line}"
        );
        let e = Cli::try_parse_from(["pvfusion", "--threads", "0", "check", "d"]).unwrap_err();
        let line = usage_error_line(&e.to_string());
        assert!(line.contains("--threads") && line.contains("0"), "{line}");
    }

    #[test]
    fn cli_definition_is_consistent() {
        Cli::command().debug_assert();
    }
}
