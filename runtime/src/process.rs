//! The process's edges, the same in every binary of this project: signals, the programs it
//! starts, the temporary files it is writing, standard output as the data channel, and the one
//! `error:` line a failure ends with.
//!
//! Each binary's `main` calls [`install`] first, before any thread starts, and ends with
//! [`exit_code`]:
//! - **SIGINT, SIGTERM and SIGHUP** are taken by one thread of ours: it ends the process groups
//!   of the rig drivers we started ([`guard_process_group`]), removes the temporary files of
//!   writes in progress ([`guard_temporary`]), prints one line and exits with 128 + the signal's
//!   number (130 for SIGINT, 143 for SIGTERM). Programs we start get the default signal state
//!   back (the standard library resets the mask at spawn).
//! - **SIGXFSZ** is ignored, so a file-size limit reaches the writer as an error (EFBIG) that it
//!   reports and cleans up after, instead of killing the process silently.
//! - **A closed stdout** (`| head`) ends the command quietly with exit 0, as ripgrep does: data
//!   goes through [`DataOut`], whose writes say [`StdoutError::Closed`] instead of panicking as
//!   `println!` does.

use std::fmt::Display;
use std::io::{ErrorKind, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Mutex;

/// The most threads a thread count from the environment (`RAYON_NUM_THREADS`,
/// `CANDLE_NUM_THREADS`) may ask for. A larger one is refused ([`check_thread_counts`]) rather
/// than left to hang or panic the thread pool.
pub const MAX_THREADS: usize = 1024;

/// What the signal thread cleans up: rig drivers' process groups and temporary files.
struct Cleanup {
    groups: Vec<i32>,
    files: Vec<PathBuf>,
}

static CLEANUP: Mutex<Cleanup> = Mutex::new(Cleanup { groups: Vec::new(), files: Vec::new() });

fn cleanup() -> std::sync::MutexGuard<'static, Cleanup> {
    CLEANUP.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// While alive, a signal that ends the process ends this process group first.
#[derive(Debug)]
pub struct GroupGuard(i32);

/// Registers the process group `pgid` (a rig driver's, made at spawn) for the signal thread.
pub fn guard_process_group(pgid: i32) -> GroupGuard {
    cleanup().groups.push(pgid);
    GroupGuard(pgid)
}

impl Drop for GroupGuard {
    fn drop(&mut self) {
        let mut c = cleanup();
        if let Some(i) = c.groups.iter().position(|&g| g == self.0) {
            c.groups.swap_remove(i);
        }
    }
}

/// While alive, a signal that ends the process removes this file first.
#[derive(Debug)]
pub struct TemporaryGuard(PathBuf);

/// Registers the temporary file or folder `path` (a write in progress) for the signal thread.
pub fn guard_temporary(path: &Path) -> TemporaryGuard {
    cleanup().files.push(path.to_path_buf());
    TemporaryGuard(path.to_path_buf())
}

impl Drop for TemporaryGuard {
    fn drop(&mut self) {
        let mut c = cleanup();
        if let Some(i) = c.files.iter().position(|f| *f == self.0) {
            c.files.swap_remove(i);
        }
    }
}

/// The signals the signal thread takes.
const ENDING: [libc::c_int; 3] = [libc::SIGINT, libc::SIGTERM, libc::SIGHUP];

fn signal_name(signal: libc::c_int) -> &'static str {
    match signal {
        libc::SIGINT => "SIGINT",
        libc::SIGTERM => "SIGTERM",
        libc::SIGHUP => "SIGHUP",
        _ => "a signal",
    }
}

/// Sets up the process's signal handling (see the module's documentation). Call it first in
/// `main`, before any thread is started: threads inherit the signal mask it sets.
pub fn install() {
    // SAFETY: `signal` with SIG_IGN installs no handler code; sigset_t is plain data that
    // sigemptyset/sigaddset initialise before pthread_sigmask reads it.
    let blocked = unsafe {
        libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        for s in ENDING {
            libc::sigaddset(&mut set, s);
        }
        libc::pthread_sigmask(libc::SIG_BLOCK, &set, std::ptr::null_mut()) == 0
    };
    if !blocked {
        return; // The default actions stay: the process still ends, only without the cleanup.
    }
    let spawned = std::thread::Builder::new().name("signals".into()).spawn(|| loop {
        // SAFETY: as above; sigwait writes the received signal's number into `signal`.
        let signal = unsafe {
            let mut set: libc::sigset_t = std::mem::zeroed();
            libc::sigemptyset(&mut set);
            for s in ENDING {
                libc::sigaddset(&mut set, s);
            }
            let mut signal: libc::c_int = 0;
            if libc::sigwait(&set, &mut signal) != 0 {
                continue;
            }
            signal
        };
        end_by_signal(signal);
    });
    if spawned.is_err() {
        // No thread to take them: unblock, so the signals keep their default action.
        // SAFETY: as above.
        unsafe {
            let mut set: libc::sigset_t = std::mem::zeroed();
            libc::sigemptyset(&mut set);
            for s in ENDING {
                libc::sigaddset(&mut set, s);
            }
            libc::pthread_sigmask(libc::SIG_UNBLOCK, &set, std::ptr::null_mut());
        }
    }
}

fn end_by_signal(signal: libc::c_int) -> ! {
    let c = cleanup();
    for &pgid in &c.groups {
        // SAFETY: kill(2) with a negative pid signals the process group a rig driver leads; it
        // touches no memory of ours.
        unsafe { libc::kill(-pgid, libc::SIGKILL) };
    }
    for file in &c.files {
        // A temporary file, or a temporary folder (a model folder being written).
        if std::fs::remove_file(file).is_err() {
            let _ = std::fs::remove_dir_all(file);
        }
    }
    let _ = writeln!(std::io::stderr(), "error: interrupted by {}", signal_name(signal));
    std::process::exit(128 + signal);
}

/// Refuses a thread count from the environment that is not a number from 1 to [`MAX_THREADS`]
/// (rayon's pool would panic or hang on it).
pub fn check_thread_counts() -> Result<(), ThreadCountError> {
    for variable in ["RAYON_NUM_THREADS", "CANDLE_NUM_THREADS"] {
        let Some(value) = std::env::var_os(variable) else { continue };
        let text = value.to_string_lossy();
        match text.trim().parse::<u64>() {
            // rayon reads 0 as "the default".
            Ok(n) if n as u128 <= MAX_THREADS as u128 => {}
            _ => return Err(ThreadCountError { variable, value: text.into_owned() }),
        }
    }
    Ok(())
}

/// A thread count from the environment that cannot be honoured.
#[derive(Debug, thiserror::Error)]
#[error("{variable}={value:?}: a thread count must be a whole number from 0 (the default) to {MAX_THREADS}")]
pub struct ThreadCountError {
    pub variable: &'static str,
    pub value: String,
}

/// A write to standard output that failed.
#[derive(Debug, thiserror::Error)]
pub enum StdoutError {
    /// The reader went away (a broken pipe): the command ends quietly with exit 0.
    #[error("stdout is closed")]
    Closed,
    #[error("cannot write to stdout: {0}")]
    Write(std::io::Error),
}

impl From<std::io::Error> for StdoutError {
    fn from(e: std::io::Error) -> StdoutError {
        if e.kind() == ErrorKind::BrokenPipe {
            StdoutError::Closed
        } else {
            StdoutError::Write(e)
        }
    }
}

/// Standard output as the data channel: lines of data, or bytes where a format streams
/// (`--trace -`). Line-buffered, as `println!`.
pub struct DataOut(std::io::StdoutLock<'static>);

/// Standard output, locked for this thread.
pub fn data_out() -> DataOut {
    DataOut(std::io::stdout().lock())
}

impl DataOut {
    /// Writes `line` and a newline.
    pub fn line(&mut self, line: impl Display) -> Result<(), StdoutError> {
        writeln!(self.0, "{line}")?;
        Ok(())
    }

    /// Writes `bytes` and flushes them.
    pub fn bytes(&mut self, bytes: &[u8]) -> Result<(), StdoutError> {
        self.0.write_all(bytes)?;
        self.0.flush()?;
        Ok(())
    }
}

/// Whether `error` or one of its causes is a closed stdout.
pub fn is_closed_stdout(error: &(dyn std::error::Error + 'static)) -> bool {
    let mut cause = Some(error);
    while let Some(e) = cause {
        if matches!(e.downcast_ref::<StdoutError>(), Some(StdoutError::Closed)) {
            return true;
        }
        cause = e.source();
    }
    false
}

/// The one line that states `error`: its causes joined by ": ", each left out where the text
/// before already says it (a message that embeds its source), and control characters (a
/// newline in a label) escaped so the line stays one line.
pub fn error_line(error: &(dyn std::error::Error + 'static)) -> String {
    let mut line = error.to_string();
    let mut cause = error.source();
    while let Some(e) = cause {
        let text = e.to_string();
        if !line.contains(&text) {
            line.push_str(": ");
            line.push_str(&text);
        }
        cause = e.source();
    }
    line.chars().flat_map(|c| if c.is_control() { c.escape_default().collect::<Vec<_>>() } else { vec![c] }).collect()
}

/// How a command ends: exit 0 on success or on a closed stdout; otherwise its one `error:` line
/// on stderr and exit 2.
pub fn exit_code<E: AsRef<dyn std::error::Error>>(result: Result<(), E>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) if is_closed_stdout(e.as_ref()) => ExitCode::SUCCESS,
        Err(e) => {
            let _ = writeln!(std::io::stderr(), "error: {}", error_line(e.as_ref()));
            ExitCode::from(2)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    #[error("outer: {0}")]
    struct Embeds(#[source] std::io::Error);

    #[derive(Debug, thiserror::Error)]
    #[error("loading the model")]
    struct Context(#[source] std::io::Error);

    #[test]
    fn an_error_is_one_line_naming_each_cause_once() {
        let embedded = Embeds(std::io::Error::other("disk on fire"));
        assert_eq!(error_line(&embedded), "outer: disk on fire");
        let chained = Context(std::io::Error::other("label `a\nb` is bad"));
        assert_eq!(error_line(&chained), "loading the model: label `a\\nb` is bad");
    }

    #[test]
    fn a_broken_pipe_is_a_closed_stdout_and_other_errors_are_not() {
        let closed = StdoutError::from(std::io::Error::from(ErrorKind::BrokenPipe));
        assert!(is_closed_stdout(&closed));
        let full = StdoutError::from(std::io::Error::from(ErrorKind::StorageFull));
        assert!(!is_closed_stdout(&full));
        // A broken pipe elsewhere (a rig driver's stdin) is an error, not a closed stdout.
        assert!(!is_closed_stdout(&std::io::Error::from(ErrorKind::BrokenPipe)));
    }

    #[test]
    fn guards_register_and_unregister() {
        let g = guard_process_group(-12345);
        let f = guard_temporary(Path::new("/nonexistent/.x.tmp"));
        assert!(cleanup().groups.contains(&-12345));
        assert!(cleanup().files.iter().any(|p| p == Path::new("/nonexistent/.x.tmp")));
        drop((g, f));
        assert!(!cleanup().groups.contains(&-12345));
        assert!(!cleanup().files.iter().any(|p| p == Path::new("/nonexistent/.x.tmp")));
    }
}
