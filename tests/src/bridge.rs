//! The Zenoh bridge as a process, for the tests across hosts (loopback only).

use std::net::TcpListener;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::bridge_bin;
use crate::daemon::{collect_lines, signal};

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
    lines: Arc<Mutex<Vec<String>>>,
    log: std::path::PathBuf,
}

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
        let lines = collect_lines(&mut child);
        let mut b = Bridge {
            child: Some(child),
            endpoint,
            lines,
            log,
        };
        let started = Instant::now();
        while !b
            .lines
            .lock()
            .expect("lines")
            .iter()
            .any(|l| l == "s2m2-bridge: ready")
        {
            if let Some(status) = b.child.as_mut().and_then(|c| c.try_wait().ok().flatten()) {
                panic!(
                    "s2m2-bridge exited with {status} at start:\n{}",
                    b.log_text()
                );
            }
            assert!(
                started.elapsed() < Duration::from_secs(60),
                "s2m2-bridge did not start:\n{}",
                b.log_text()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        b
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
            signal(c.id(), libc::SIGTERM);
            let started = Instant::now();
            while matches!(c.try_wait(), Ok(None)) && started.elapsed() < Duration::from_secs(10) {
                std::thread::sleep(Duration::from_millis(20));
            }
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}
