//! The reliability issue's second round, through the binary where each defect was seen: writes
//! that clobbered, signals and pipes, paths, the shell. Each test asserts the exit code, the one
//! `error:` line, that the gallery (or other output) is untouched, and that no temporary file or
//! process is left.

use std::os::unix::ffi::OsStrExt;
use std::os::unix::fs::{FileTypeExt, PermissionsExt};
use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::Duration;

mod common;
use common::{enroll, grid_folder, runtime, shipped_model};

/// A rig source whose driver, if it is ever started, leaves `marker` behind: the camera walk
/// began.
fn marking_rig(marker: &Path) -> String {
    format!("rig:touch '{}'; exit 1", marker.display())
}

/// The command's output; asserts exit 2 and that stderr ends with its one `error: ...` line,
/// holding `needle` (progress lines, "looked at ...", may come before it; nothing panicked).
fn one_error_line(c: &mut Command, needle: &str) -> Output {
    let out = c.output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    let errors: Vec<&str> = stderr.lines().filter(|l| l.starts_with("error")).collect();
    assert_eq!(errors.len(), 1, "one error line: {stderr}");
    assert_eq!(stderr.lines().last(), Some(errors[0]), "the error line is the last: {stderr}");
    assert!(errors[0].starts_with("error: ") && errors[0].contains(needle), "expected `{needle}` in: {stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    out
}

fn entries(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> =
        std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    names.sort();
    names
}

fn mkfifo(path: &Path) {
    let c = std::ffi::CString::new(path.as_os_str().as_bytes()).unwrap();
    // SAFETY: mkfifo reads a NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o644) }, 0);
}

#[test]
fn outputs_that_are_not_regular_files_are_refused_before_the_walk() {
    let dir = tempfile::tempdir().unwrap();
    let marker = dir.path().join("walk-started");
    let rig = marking_rig(&marker);
    // A gallery path that is a folder, a FIFO, or a symlink to a FIFO.
    let folder = dir.path().join("folder.gallery");
    std::fs::create_dir(&folder).unwrap();
    let fifo = dir.path().join("fifo.gallery");
    mkfifo(&fifo);
    let link = dir.path().join("link.gallery");
    std::os::unix::fs::symlink(&fifo, &link).unwrap();
    for (path, what) in [(&folder, "is a directory"), (&fifo, "is a FIFO"), (&link, "is a FIFO")] {
        one_error_line(&mut enroll(path, false, &[("mug", &rig)]), what);
        assert!(!marker.exists(), "the walk started for {}", path.display());
    }
    // A folder that does not exist.
    one_error_line(&mut enroll(&dir.path().join("missing/g.gallery"), false, &[("mug", &rig)]), "missing");
    assert!(!marker.exists());
    // A bad label: refused before the walk, and its newline escaped in the one line.
    one_error_line(&mut enroll(&dir.path().join("g.gallery"), false, &[("a\nb", &rig)]), "a\\nb");
    assert!(!marker.exists());
    assert!(std::fs::symlink_metadata(&fifo).unwrap().file_type().is_fifo());
    assert!(std::fs::symlink_metadata(&link).unwrap().file_type().is_symlink());
    assert!(std::fs::symlink_metadata(&folder).unwrap().is_dir());
    assert_eq!(entries(dir.path()), ["fifo.gallery", "folder.gallery", "link.gallery"], "nothing else is left");
}

#[test]
fn a_trace_onto_a_fifo_is_refused_with_its_name() {
    let dir = tempfile::tempdir().unwrap();
    let gallery = dir.path().join("g.gallery");
    let disc = grid_folder(dir.path(), "disc", 1);
    let out = enroll(&gallery, false, &[("disc", &disc)]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let fifo = dir.path().join("trace.png");
    mkfifo(&fifo);
    let mut c = runtime();
    c.args(["recognize", "--model"]).arg(shipped_model()).arg("--gallery").arg(&gallery);
    c.arg("--source").arg(&disc).arg("--trace").arg(&fifo);
    let out = one_error_line(&mut c, "is a FIFO");
    assert!(String::from_utf8_lossy(&out.stderr).contains(&format!("--trace {}", fifo.display())));
    assert!(out.stdout.is_empty(), "refused before the walk: no glimpse was printed");
    assert!(std::fs::symlink_metadata(&fifo).unwrap().file_type().is_fifo());
    // `--trace -` streams the PNG on stdout, the events on stderr.
    let mut c = runtime();
    c.args(["recognize", "--model"]).arg(shipped_model()).arg("--gallery").arg(&gallery);
    c.arg("--source").arg(&disc).args(["--trace", "-"]);
    let out = c.output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(&out.stdout[..8], b"\x89PNG\r\n\x1a\n");
    assert!(String::from_utf8_lossy(&out.stderr).contains("\"event\":\"decision\""));
}

#[test]
fn a_symlinked_private_gallery_is_written_through_and_keeps_its_mode() {
    let dir = tempfile::tempdir().unwrap();
    let real_dir = dir.path().join("store");
    std::fs::create_dir(&real_dir).unwrap();
    let real = real_dir.join("real.gallery");
    let disc = grid_folder(dir.path(), "disc", 1);
    let square = grid_folder(dir.path(), "square", 4);
    let out = enroll(&real, false, &[("disc", &disc)]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    std::fs::set_permissions(&real, std::fs::Permissions::from_mode(0o600)).unwrap();
    let link = dir.path().join("g.gallery");
    std::os::unix::fs::symlink("store/real.gallery", &link).unwrap();
    let out = enroll(&link, true, &[("square", &square)]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(std::fs::symlink_metadata(&link).unwrap().file_type().is_symlink(), "the link stays a link");
    assert_eq!(std::fs::metadata(&real).unwrap().permissions().mode() & 0o7777, 0o600);
    let list = runtime().args(["gallery", "list", "--model"]).arg(shipped_model()).arg("--gallery").arg(&real).output();
    assert_eq!(String::from_utf8_lossy(&list.unwrap().stdout), "disc\t1\nsquare\t1\n");
    assert_eq!(entries(&real_dir), ["real.gallery", "real.gallery.lock"]);
}

/// Spawns `c` with its stdout a pipe whose reading end is closed at once (`| head -c 0`).
fn with_closed_stdout(c: &mut Command) -> Output {
    let mut child = c.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    drop(child.stdout.take());
    child.wait_with_output().unwrap()
}

#[test]
fn a_closed_stdout_ends_quietly_and_never_hides_a_commit() {
    let dir = tempfile::tempdir().unwrap();
    let gallery = dir.path().join("g.gallery");
    let disc = grid_folder(dir.path(), "disc", 1);
    let square = grid_folder(dir.path(), "square", 4);
    let out = with_closed_stdout(&mut enroll(&gallery, false, &[("disc", &disc)]));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{stderr}");
    assert!(stderr.contains(&format!("saved {}: 1 objects, labels disc", gallery.display())), "{stderr}");
    let out = with_closed_stdout(&mut enroll(&gallery, true, &[("square", &square)]));
    assert_eq!(out.status.code(), Some(0), "{}", String::from_utf8_lossy(&out.stderr));
    let mut list = runtime();
    list.args(["gallery", "list", "--model"]).arg(shipped_model()).arg("--gallery").arg(&gallery);
    let out = with_closed_stdout(&mut list);
    assert_eq!(out.status.code(), Some(0));
    assert!(out.stderr.is_empty(), "no panic, no message: {}", String::from_utf8_lossy(&out.stderr));
    let mut bench = runtime();
    bench.args(["bench", "--repeat", "1", "--model"]).arg(shipped_model());
    let out = with_closed_stdout(&mut bench);
    assert_eq!(out.status.code(), Some(0), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(!String::from_utf8_lossy(&out.stderr).contains("panicked"));
}

#[test]
fn a_file_size_limit_is_one_error_line_and_leaves_the_gallery() {
    let dir = tempfile::tempdir().unwrap();
    let gallery = dir.path().join("g.gallery");
    let disc = grid_folder(dir.path(), "disc", 1);
    let square = grid_folder(dir.path(), "square", 4);
    let out = enroll(&gallery, false, &[("disc", &disc)]).output().unwrap();
    assert!(out.status.success());
    let before = std::fs::read(&gallery).unwrap();
    // A limit of 1 KiB (in 512-byte blocks for dash, 1024 for bash: 2 blocks is at most 2 KiB,
    // below a gallery of two 256-value objects).
    let add = enroll(&gallery, true, &[("square", &square)]);
    let mut c = Command::new("sh");
    c.arg("-c").arg("ulimit -f 2 && exec \"$0\" \"$@\"").arg(add.get_program()).args(add.get_args());
    let out = one_error_line(&mut c, "file-size limit");
    assert_eq!(std::fs::read(&gallery).unwrap(), before, "the gallery is as it was");
    assert!(out.status.signal_free(), "no SIGXFSZ death");
    assert_eq!(entries(dir.path()), ["disc", "g.gallery", "g.gallery.lock", "square"], "no temporary file is left");
}

trait SignalFree {
    fn signal_free(&self) -> bool;
}

impl SignalFree for std::process::ExitStatus {
    fn signal_free(&self) -> bool {
        use std::os::unix::process::ExitStatusExt;
        self.signal().is_none()
    }
}

/// Whether a process whose command line starts with `command` runs (anchored, so the runtime's
/// own command line, which holds the rig's text, never matches).
fn alive(command: &str) -> bool {
    Command::new("pgrep").arg("-f").arg(format!("^{command}")).output().is_ok_and(|o| o.status.success())
}

#[test]
fn sigint_and_sigterm_end_the_rig_driver_and_say_so() {
    for (signal, code, name) in [(libc::SIGTERM, 143, "SIGTERM"), (libc::SIGINT, 130, "SIGINT")] {
        let dir = tempfile::tempdir().unwrap();
        let sleeper = format!("sleep 304.{code}");
        let rig = format!("rig:echo 'METAVIEW-RIG 1 5x6'; read line; {sleeper}");
        let mut c = enroll(&dir.path().join("g.gallery"), false, &[("mug", &rig)]);
        c.args(["--rig-timeout", "600"]);
        let child = c.stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap();
        let deadline = std::time::Instant::now() + Duration::from_secs(20);
        while !alive(&sleeper) {
            assert!(std::time::Instant::now() < deadline, "the driver never started");
            std::thread::sleep(Duration::from_millis(20));
        }
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(child.id() as i32, signal) };
        let out = child.wait_with_output().unwrap();
        assert_eq!(out.status.code(), Some(code));
        assert_eq!(String::from_utf8_lossy(&out.stderr).trim(), format!("error: interrupted by {name}"));
        std::thread::sleep(Duration::from_millis(100));
        assert!(!alive(&sleeper), "the driver was left running after {name}");
        assert!(entries(dir.path()).is_empty(), "{:?}", entries(dir.path()));
    }
}

#[test]
fn a_non_utf8_gallery_path_works() {
    let dir = tempfile::tempdir().unwrap();
    let gallery = dir.path().join(std::ffi::OsStr::from_bytes(b"g\xff.gallery"));
    let disc = grid_folder(dir.path(), "disc", 1);
    let out = enroll(&gallery, false, &[("disc", &disc)]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(gallery.is_file());
    assert!(String::from_utf8_lossy(&out.stdout).contains("\"event\":\"gallery\""));
}

#[test]
fn the_demo_starts_the_simulator_without_a_shell() {
    let dir = tempfile::tempdir().unwrap();
    let marker = dir.path().join("injected");
    // A "simulator" whose path would run a command (in the runtime's folder, `dir`) if it went
    // through a shell.
    let folder = dir.path().join("x'; touch injected; '");
    std::fs::create_dir(&folder).unwrap();
    let sim = folder.join("sim");
    std::fs::write(&sim, "#!/bin/sh\nexit 3\n").unwrap();
    std::fs::set_permissions(&sim, std::fs::Permissions::from_mode(0o755)).unwrap();
    let mut c = runtime();
    c.current_dir(dir.path()).args(["demo", "--model"]).arg(shipped_model()).arg("--sim").arg(&sim);
    let out = c.output().unwrap();
    assert_eq!(out.status.code(), Some(2), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stderr).contains("exited before its greeting"));
    assert!(!marker.exists(), "the path ran through a shell");
}

#[test]
fn bench_runs_tract_only_when_asked() {
    let bench = |extra: &[&str]| {
        let out =
            runtime().args(["bench", "--repeat", "1", "--json", "--model"]).arg(shipped_model()).args(extra).output();
        let out = out.unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        serde_json::from_slice::<serde_json::Value>(&out.stdout).unwrap()
    };
    assert!(bench(&[]).get("tract_glimpse_us").is_none());
    let with = bench(&["--tract"]);
    assert!(with.get("tract_glimpse_us").is_some() && with.get("tract_over_native").is_some());
}
