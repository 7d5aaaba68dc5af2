//! Running `s2m2d` as a real process in a private iceoryx2 prefix, and
//! cleaning up after it.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use s2m2_client::{Client, ClientOptions};
use s2m2_schemas::StatusReport;

use crate::{s2m2d_bin, workspace_root};

/// The tiny checkpoint shipped with the repository.
pub fn tiny_checkpoint() -> PathBuf {
    workspace_root().join("core/tests/fixtures/tiny/weights.pth")
}

/// A prefix no other test (or test run) uses: `t<pid>_<name>_`.
///
/// # Panics
/// When another test of this process took a prefix that starts with this
/// one or that this one starts with: the [`Daemon`] fixture's cleanup of
/// one would remove the other's iceoryx2 files while its daemon runs.
pub fn unique_prefix(name: &str) -> String {
    static TAKEN: std::sync::Mutex<Vec<String>> = std::sync::Mutex::new(Vec::new());
    let prefix = format!("t{}_{name}_", std::process::id());
    let mut taken = TAKEN.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(other) = taken
        .iter()
        .find(|t| t.starts_with(&prefix) || prefix.starts_with(t.as_str()))
    {
        panic!("test prefix {prefix:?} overlaps {other:?}: choose another name");
    }
    taken.push(prefix.clone());
    prefix
}

/// Files in /dev/shm that start with `prefix`.
pub fn shm_files(prefix: &str) -> Vec<String> {
    let mut out: Vec<String> = std::fs::read_dir("/dev/shm")
        .map(|d| {
            d.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.starts_with(prefix))
                .collect()
        })
        .unwrap_or_default();
    out.sort();
    out
}

/// Files of `prefix` that matter: everything but iceoryx2's 16-byte node
/// counter (`*global_mgmt`), which it keeps per prefix on purpose.
pub fn leftover_shm_files(prefix: &str) -> Vec<String> {
    shm_files(prefix)
        .into_iter()
        .filter(|f| !f.ends_with("global_mgmt"))
        .collect()
}

/// Removes every file of `prefix` from /dev/shm and iceoryx2's root folder
/// (what crashed processes of a test leave behind).
pub fn remove_prefix_files(prefix: &str) {
    for f in shm_files(prefix) {
        let _ = std::fs::remove_file(Path::new("/dev/shm").join(f));
    }
    fn walk(dir: &Path, prefix: &str) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for e in entries.flatten() {
            let path = e.path();
            let name = e.file_name().to_string_lossy().into_owned();
            if path.is_dir() {
                walk(&path, prefix);
            } else if name.starts_with(prefix) {
                let _ = std::fs::remove_file(&path);
            }
        }
    }
    walk(Path::new("/tmp/iceoryx2"), prefix);
}

/// A running daemon; killed and cleaned up when dropped.
#[derive(Debug)]
pub struct Daemon {
    child: Option<Child>,
    pub prefix: String,
    pub log: PathBuf,
    args: Vec<String>,
    /// Environment variables set for `s2m2d` (and its restarts).
    env: Vec<(String, String)>,
}

impl Daemon {
    /// Starts `s2m2d` on the tiny checkpoint in `prefix`, with a 50 ms
    /// housekeeping tick, debug logging to a file, and `extra` arguments; waits
    /// until it serves.
    ///
    /// # Panics
    /// When it does not start within 60 s.
    pub fn start(prefix: &str, extra: &[&str]) -> Daemon {
        Self::start_with(prefix, Some(&tiny_checkpoint()), extra)
    }

    /// Starts `s2m2d` without a checkpoint (the classical engine only),
    /// otherwise as [`Daemon::start`].
    ///
    /// # Panics
    /// When it does not start within 60 s.
    pub fn start_classical(prefix: &str, extra: &[&str]) -> Daemon {
        Self::start_with(prefix, None, extra)
    }

    /// Starts `s2m2d` with `checkpoint` (or none), otherwise as [`Daemon::start`].
    ///
    /// # Panics
    /// When it does not start within 60 s.
    pub fn start_with(prefix: &str, checkpoint: Option<&Path>, extra: &[&str]) -> Daemon {
        let mut d = Self::configured(prefix, checkpoint, extra);
        d.spawn();
        d
    }

    /// The daemon `start_with` starts, not started yet.
    fn configured(prefix: &str, checkpoint: Option<&Path>, extra: &[&str]) -> Daemon {
        let log = std::env::temp_dir().join(format!("{prefix}daemon.log"));
        let mut args: Vec<String> = Vec::new();
        if let Some(ckpt) = checkpoint {
            args.push("--checkpoint".into());
            args.push(ckpt.to_string_lossy().into_owned());
        }
        args.extend(
            [
                "--ipc-prefix",
                prefix,
                "--housekeeping-ms",
                "50",
                "--log",
                "debug",
            ]
            .iter()
            .map(|s| s.to_string()),
        );
        args.extend(extra.iter().map(|s| s.to_string()));
        Daemon {
            child: None,
            prefix: prefix.to_owned(),
            log,
            args,
            env: Vec::new(),
        }
    }

    /// As [`Daemon::start`] (the tiny checkpoint), with `env` set for the
    /// daemon's process.
    ///
    /// # Panics
    /// When it does not start within 60 s.
    pub fn start_with_env(prefix: &str, extra: &[&str], env: &[(&str, &str)]) -> Daemon {
        let mut d = Self::configured(prefix, Some(&tiny_checkpoint()), extra);
        d.env = env
            .iter()
            .map(|(k, v)| ((*k).to_owned(), (*v).to_owned()))
            .collect();
        d.spawn();
        d
    }

    fn spawn(&mut self) {
        let log = std::fs::File::create(&self.log).expect("daemon log file");
        let child = Command::new(s2m2d_bin())
            .args(&self.args)
            .envs(self.env.iter().map(|(k, v)| (k, v)))
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .expect("s2m2d starts");
        self.child = Some(child);
        let started = Instant::now();
        while !self.log_text().contains("server: serving") {
            if let Some(status) = self
                .child
                .as_mut()
                .and_then(|c| c.try_wait().ok().flatten())
            {
                panic!("s2m2d exited with {status} at start:\n{}", self.log_text());
            }
            assert!(
                started.elapsed() < Duration::from_secs(60),
                "s2m2d did not start:\n{}",
                self.log_text()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Starts the same daemon again after it ended.
    pub fn restart(&mut self) {
        assert!(self.child.is_none(), "restart of a running daemon");
        self.spawn();
    }

    /// The daemon's process id.
    pub fn pid(&self) -> u32 {
        self.child.as_ref().map_or(0, Child::id)
    }

    /// Everything the daemon wrote to stderr so far.
    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// `kill -9` and reap.
    pub fn kill9(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// Sends SIGTERM and waits up to `timeout` for the exit status.
    ///
    /// # Panics
    /// When it does not exit in time.
    pub fn terminate(&mut self, timeout: Duration) -> ExitStatus {
        self.send_signal(libc::SIGTERM);
        self.wait_exit(timeout)
    }

    /// Sends `sig` to the running daemon.
    ///
    /// # Panics
    /// When the daemon is not running.
    pub fn send_signal(&self, sig: i32) {
        let c = self.child.as_ref().expect("daemon running");
        signal(c.id(), sig);
    }

    /// Whether the daemon process is still running (not exited).
    pub fn running(&mut self) -> bool {
        self.child
            .as_mut()
            .is_some_and(|c| matches!(c.try_wait(), Ok(None)))
    }

    /// Waits up to `timeout` for the daemon to exit and reaps it.
    ///
    /// # Panics
    /// When it does not exit in time (it is then killed).
    pub fn wait_exit(&mut self, timeout: Duration) -> ExitStatus {
        let mut c = self.child.take().expect("daemon running");
        let started = Instant::now();
        loop {
            if let Ok(Some(status)) = c.try_wait() {
                return status;
            }
            if started.elapsed() > timeout {
                let _ = c.kill();
                let _ = c.wait();
                panic!(
                    "s2m2d did not exit within {timeout:?}:\n{}",
                    self.log_text()
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

/// A folder for `s2m2d --test-hold-dir` and its hold file: while the file
/// exists, every request that gets the engine waits before computing. Drop
/// releases the engine and removes the folder.
#[derive(Debug)]
pub struct EngineHold {
    dir: PathBuf,
}

impl EngineHold {
    /// A fresh folder for the daemon under `prefix`, with the engine
    /// released (no hold file yet).
    ///
    /// # Panics
    /// When the folder cannot be made.
    pub fn new(prefix: &str) -> EngineHold {
        let dir = std::env::temp_dir().join(format!("{prefix}hold"));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("hold folder");
        EngineHold { dir }
    }

    /// The daemon's arguments that make it obey this hold.
    pub fn args(&self) -> [String; 2] {
        [
            "--test-hold-dir".to_owned(),
            self.dir.to_string_lossy().into_owned(),
        ]
    }

    /// From now on, a request that gets the engine waits before computing.
    ///
    /// # Panics
    /// When the file cannot be written.
    pub fn hold(&self) {
        std::fs::write(self.dir.join("hold"), b"").expect("hold file");
    }

    /// Lets every waiting request (and every later one) compute.
    ///
    /// # Panics
    /// When the file exists and cannot be removed.
    pub fn release(&self) {
        match std::fs::remove_file(self.dir.join("hold")) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => panic!("cannot remove the hold file: {e}"),
        }
    }
}

impl Drop for EngineHold {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        self.kill9();
        remove_prefix_files(&self.prefix);
    }
}

/// Sends `sig` to process `pid`.
pub fn signal(pid: u32, sig: i32) {
    // SAFETY: kill(2) with a pid we spawned; no memory is involved.
    unsafe {
        libc::kill(pid as i32, sig);
    }
}

/// Waits until `cond` holds, checking every 20 ms, for at most `timeout`.
pub fn wait_until(timeout: Duration, mut cond: impl FnMut() -> bool) -> bool {
    let started = Instant::now();
    while started.elapsed() < timeout {
        if cond() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    cond()
}

/// Polls the daemon's status under `prefix` until `cond` holds, for at most
/// `timeout`, and returns the report that satisfied it.
///
/// # Panics
/// When it does not hold in time (with the last report and `what`).
pub fn wait_for_status(
    prefix: &str,
    timeout: Duration,
    what: &str,
    mut cond: impl FnMut(&StatusReport) -> bool,
) -> StatusReport {
    let mut last = None;
    let held = wait_until(timeout, || {
        let report = status(prefix);
        let ok = cond(&report);
        last = Some(report);
        ok
    });
    let report = last.unwrap_or_else(|| status(prefix));
    assert!(
        held,
        "{what}: not so within {timeout:?}; last status: totals {:?}, engine busy {}, in \
         progress {:?}",
        report.totals, report.engine_busy, report.in_progress
    );
    report
}

/// The daemon's status once nothing is pending: every request received is
/// counted as answered, refused, dropped, … The daemon counts an answer
/// after sending it and republishes after that, so the report read right
/// after receiving an answer may still be the one before.
pub fn settled(prefix: &str) -> StatusReport {
    wait_for_status(prefix, Duration::from_secs(300), "nothing pending", |s| {
        s.totals.pending == 0
    })
}

/// A client of the daemon under `prefix`.
pub fn client(prefix: &str) -> Client {
    Client::connect(&ClientOptions {
        ipc_prefix: prefix.to_owned(),
        ..ClientOptions::default()
    })
    .expect("client connects")
}

/// The daemon's status report under `prefix` (waits up to 10 s for it).
pub fn status(prefix: &str) -> StatusReport {
    s2m2_client::read_status(
        &ClientOptions {
            ipc_prefix: prefix.to_owned(),
            ..ClientOptions::default()
        },
        Duration::from_secs(10),
    )
    .expect("status report")
}

/// A deterministic textured RGB image, shifted right by `shift` pixels.
pub fn textured(w: usize, h: usize, shift: usize) -> Vec<u8> {
    let mut v = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let xs = x + shift;
                v.push(((xs * 37 + y * 11 + c * 53) % 97 + (xs * xs / 7 + y * 3) % 61 + 40) as u8);
            }
        }
    }
    v
}

/// Lines a child prints on its (piped) stdout, collected by a thread.
pub fn collect_lines(child: &mut Child) -> Arc<Mutex<Vec<String>>> {
    let lines = Arc::new(Mutex::new(Vec::new()));
    let stdout = child.stdout.take().expect("piped stdout");
    let sink = Arc::clone(&lines);
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            sink.lock().expect("lines").push(line);
        }
    });
    lines
}

/// A daemon started with an engine hold (`--test-hold-dir`) and `extra`
/// arguments, and the hold that controls it.
pub fn held_daemon(prefix: &str, extra: &[&str]) -> (Daemon, EngineHold) {
    held_daemon_with_env(prefix, extra, &[])
}

/// As [`held_daemon`], with `env` set for the daemon's process.
pub fn held_daemon_with_env(
    prefix: &str,
    extra: &[&str],
    env: &[(&str, &str)],
) -> (Daemon, EngineHold) {
    let hold = EngineHold::new(prefix);
    let hold_args = hold.args();
    let mut args: Vec<&str> = hold_args.iter().map(String::as_str).collect();
    args.extend_from_slice(extra);
    (Daemon::start_with_env(prefix, &args, env), hold)
}
