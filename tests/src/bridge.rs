//! The Zenoh bridge as a process, for the tests across hosts (loopback only).

use std::io::{BufRead, BufReader};
use std::net::TcpListener;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use crate::bridge_bin;
use crate::daemon::signal;

/// A free TCP port on 127.0.0.1 (bound and released: another process could
/// take it in between, which the bridge would report at start).
pub fn free_port() -> u16 {
    let l = TcpListener::bind("127.0.0.1:0").expect("bind an ephemeral port");
    l.local_addr().expect("local address").port()
}

/// A running `s2m2-bridge`; stopped with SIGTERM (then killed) when dropped.
#[derive(Debug)]
pub struct Bridge {
    child: Option<Child>,
    /// The endpoint it listens on, `tcp/127.0.0.1:PORT`.
    pub endpoint: String,
    log: std::path::PathBuf,
}

/// How long the bridge may take to start, and to stop after SIGTERM.
const PATIENCE: Duration = Duration::from_secs(60);

impl Bridge {
    /// Starts the bridge for the daemon under `prefix`, listening on a free
    /// loopback port, with `extra` arguments; waits for its `ready` line.
    ///
    /// # Panics
    /// When it exits or is not ready within 60 s.
    pub fn start(prefix: &str, extra: &[&str]) -> Bridge {
        let endpoint = format!("tcp/127.0.0.1:{}", free_port());
        let log = std::env::temp_dir().join(format!("{prefix}bridge.log"));
        let mut child = Command::new(bridge_bin())
            .args(["--listen", &endpoint, "--ipc-prefix", prefix])
            .args(extra)
            .env("S2M2_LOG", "debug")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(&log).expect("bridge log file"))
            .spawn()
            .expect("s2m2-bridge starts");
        // Its stdout, line by line; the channel closes when it exits.
        let stdout = child.stdout.take().expect("piped stdout");
        let (tx, lines) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        let b = Bridge {
            child: Some(child),
            endpoint,
            log,
        };
        let deadline = Instant::now() + PATIENCE;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match lines.recv_timeout(left) {
                Ok(line) if line == "s2m2-bridge: ready" => return b,
                Ok(_) => {}
                Err(mpsc::RecvTimeoutError::Disconnected) => {
                    panic!("s2m2-bridge exited at start:\n{}", b.log_text())
                }
                Err(mpsc::RecvTimeoutError::Timeout) => {
                    panic!("s2m2-bridge did not start:\n{}", b.log_text())
                }
            }
        }
    }

    /// Everything the bridge logged so far.
    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// Whether the process still runs.
    pub fn running(&mut self) -> bool {
        self.child
            .as_mut()
            .is_some_and(|c| matches!(c.try_wait(), Ok(None)))
    }

    /// The bridge's process id.
    pub fn pid(&self) -> u32 {
        self.child.as_ref().map_or(0, Child::id)
    }
}

impl Drop for Bridge {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let pid = c.id();
            signal(pid, libc::SIGTERM);
            // Wait for the exit itself (on a thread, so that it can time out).
            let (tx, exited) = mpsc::channel();
            std::thread::spawn(move || {
                let _ = tx.send(c.wait());
            });
            if exited.recv_timeout(PATIENCE).is_err() {
                signal(pid, libc::SIGKILL);
                let _ = exited.recv();
            }
        }
    }
}
