//! `s2m2d` as a service: `--check-config` (the effective configuration and
//! the shared-memory budget, without creating any iceoryx2 resource) and
//! its log on a pipe, a terminal and the journal's stream.

use std::io::{BufRead, BufReader, Read};
use std::os::fd::{AsFd, OwnedFd};
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};

use s2m2_tests::daemon::{remove_prefix_files, shm_files, tiny_checkpoint, unique_prefix};
use s2m2_tests::s2m2d_bin;

fn tmp(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("service-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

/// Files of `prefix` in /dev/shm and under iceoryx2's root folder.
fn ipc_files(prefix: &str) -> Vec<String> {
    fn walk(dir: &Path, prefix: &str, out: &mut Vec<String>) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with(prefix) {
                out.push(e.path().display().to_string());
            }
            if e.path().is_dir() {
                walk(&e.path(), prefix, out);
            }
        }
    }
    let mut out = shm_files(prefix);
    walk(Path::new("/tmp/iceoryx2"), prefix, &mut out);
    out
}

fn check_config(args: &[&str]) -> Output {
    Command::new(s2m2d_bin())
        .args(args)
        .arg("--check-config")
        .stdin(Stdio::null())
        .output()
        .expect("s2m2d runs")
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// The budget section of a report: its `#   key = value` lines as TOML.
fn budget(report: &str) -> toml::Table {
    let lines: Vec<&str> = report
        .lines()
        .skip_while(|l| !l.starts_with("# Shared memory"))
        .filter_map(|l| l.strip_prefix("#   "))
        .collect();
    toml::from_str(&lines.join("\n")).unwrap_or_else(|e| panic!("{e}\n{report}"))
}

fn int(t: &toml::Table, key: &str) -> u64 {
    t.get(key)
        .and_then(toml::Value::as_integer)
        .unwrap_or_else(|| panic!("no {key} in {t:?}")) as u64
}

/// The line `key = …` of a report, with its origin comment.
fn line<'a>(report: &'a str, key: &str) -> &'a str {
    report
        .lines()
        .find(|l| l.starts_with(&format!("{key} = ")))
        .unwrap_or_else(|| panic!("no {key} in\n{report}"))
}

/// daemon/README.md's rules, worked out independently of the daemon: a
/// response is the 64-byte header and three f32 planes, a preview the same
/// at scale 2, a request two images of 4 bytes a pixel; the daemon's
/// segment holds clients × 2 × in flight × 6 responses, a client's
/// 2 × in flight + 1 requests, and each stream's final and preview
/// segments subscribers × 3 + 3 results each.
fn expected_total(clients: u64, in_flight: u64, w: u64, h: u64, subscribers: &[u64]) -> u64 {
    let response = 64 + 3 * w * h * 4;
    let preview = 64 + 3 * (w / 2) * (h / 2) * 4;
    let request = 2 * w * h * 4;
    let streams: u64 = subscribers
        .iter()
        .map(|s| (s * 3 + 3) * (response + preview))
        .sum();
    clients * 2 * in_flight * 6 * response + clients * (2 * in_flight + 1) * request + streams
}

#[test]
fn check_config_prints_the_effective_values_and_the_budget_and_creates_nothing() {
    let prefix = unique_prefix("checkcfg");
    remove_prefix_files(&prefix);
    let dir = tmp("checkcfg");
    let file = dir.join("s2m2d.toml");
    std::fs::create_dir_all(dir.join("models")).expect("dir");
    std::fs::copy(tiny_checkpoint(), dir.join("models/tiny.pth")).expect("copy");
    std::fs::write(
        &file,
        format!(
            "checkpoint = \"models/tiny.pth\"\n\
             service_name = \"svc-check\"\n\
             ipc_prefix = \"{prefix}\"\n\
             max_clients = 3\n\
             in_flight_per_client = 2\n\
             max_frame_width = 640\n\
             max_frame_height = 480\n\
             queue_policy = \"reject\"\n\
             \n\
             [[stream]]\n\
             name = \"front\"\n\
             max_subscribers = 2\n"
        ),
    )
    .expect("config");
    let file_arg = file.to_string_lossy().into_owned();
    let out = check_config(&["--config", &file_arg, "--lane-depth", "2"]);
    let report = text(&out.stdout);
    assert_eq!(out.status.code(), Some(0), "{report}{}", text(&out.stderr));

    // Every value, as TOML that is a configuration itself.
    let table: toml::Table = toml::from_str(&report).unwrap_or_else(|e| panic!("{e}\n{report}"));
    let get = |k: &str| {
        table
            .get(k)
            .unwrap_or_else(|| panic!("no {k} in\n{report}"))
    };
    // From the file ...
    assert_eq!(get("service_name").as_str(), Some("svc-check"));
    assert_eq!(get("max_clients").as_integer(), Some(3));
    assert_eq!(get("max_frame_width").as_integer(), Some(640));
    assert_eq!(get("queue_policy").as_str(), Some("reject"));
    let ckpt = get("checkpoint").as_str().expect("checkpoint");
    assert_eq!(
        Path::new(ckpt),
        std::fs::canonicalize(dir.join("models/tiny.pth")).expect("canonical"),
        "the checkpoint relative to the file, written absolute"
    );
    let stream = &get("stream").as_array().expect("streams")[0];
    assert_eq!(stream.get("name").and_then(|v| v.as_str()), Some("front"));
    // ... a flag ...
    assert_eq!(get("lane_depth").as_integer(), Some(2));
    // ... and defaults.
    assert_eq!(get("refinement_iterations").as_integer(), Some(3));
    assert_eq!(get("housekeeping_interval_ms").as_integer(), Some(500));
    assert_eq!(get("classical_paths").as_integer(), Some(5));
    assert!(line(&report, "max_clients").ends_with("# file"), "{report}");
    assert!(line(&report, "lane_depth").ends_with("# flag"), "{report}");
    assert!(
        line(&report, "unit_target_ms").ends_with("# default"),
        "{report}"
    );
    assert!(report.contains("the network from"), "{report}");
    assert!(report.contains("a PyTorch .pth archive"), "{report}");

    // The budget: the README's rules computed here.
    let b = budget(&report);
    assert_eq!(
        int(&b, "total_reserved_bytes"),
        expected_total(3, 2, 640, 480, &[2]),
        "{report}"
    );
    assert_eq!(
        int(&b, "responses_reserved_bytes"),
        3 * 2 * 2 * 6 * (64 + 3 * 640 * 480 * 4)
    );
    assert_eq!(int(&b, "request_chunks_per_client"), 5);

    // The report read back as the configuration gives the same report.
    let again_file = dir.join("effective.toml");
    std::fs::write(&again_file, &report).expect("write");
    let again = check_config(&["--config", &again_file.to_string_lossy()]);
    assert_eq!(again.status.code(), Some(0), "{}", text(&again.stderr));
    let again = text(&again.stdout);
    let values = |r: &str| -> Vec<String> {
        r.lines()
            .filter(|l| !l.starts_with('#'))
            .map(|l| l.split("  #").next().unwrap_or(l).trim().to_owned())
            .collect()
    };
    assert_eq!(values(&again), values(&report), "{again}");
    assert_eq!(budget(&again), b);

    // More clients, more shared memory, by the same rules.
    let more = check_config(&["--config", &file_arg, "--max-clients", "4"]);
    assert_eq!(more.status.code(), Some(0), "{}", text(&more.stderr));
    let more = budget(&text(&more.stdout));
    assert!(int(&more, "total_reserved_bytes") > int(&b, "total_reserved_bytes"));
    assert_eq!(
        int(&more, "total_reserved_bytes"),
        expected_total(4, 2, 640, 480, &[2])
    );

    // Nothing of the prefix exists: no node, no segment, no socket.
    assert_eq!(ipc_files(&prefix), Vec::<String>::new());
    std::fs::remove_dir_all(&dir).expect("cleanup");
}

#[test]
fn check_config_of_the_defaults_serves_the_classical_engine() {
    let prefix = unique_prefix("checkdef");
    let out = check_config(&["--ipc-prefix", &prefix]);
    let report = text(&out.stdout);
    assert_eq!(out.status.code(), Some(0), "{report}{}", text(&out.stderr));
    assert!(report.contains("# checkpoint: none"), "{report}");
    assert!(report.contains("the classical engine"), "{report}");
    assert!(line(&report, "ipc_prefix").ends_with("# flag"), "{report}");
    assert!(
        line(&report, "max_clients").ends_with("# default"),
        "{report}"
    );
    let b = budget(&report);
    assert_eq!(
        int(&b, "total_reserved_bytes"),
        expected_total(8, 2, 2448, 2048, &[])
    );
    assert_eq!(ipc_files(&prefix), Vec::<String>::new());
}

#[test]
fn check_config_exits_2_naming_the_bad_field() {
    let prefix = unique_prefix("checkbad");
    let dir = tmp("checkbad");
    let cases: [(&str, &[&str], &str); 5] = [
        ("max_clients = 0\n", &[], "max_clients"),
        (
            "lane_depth = 3\nin_flight_per_client = 2\n",
            &[],
            "lane_depth",
        ),
        ("no_such_key = 1\n", &[], "no_such_key"),
        (
            "max_clients = 2\n",
            &["--max-in-progress", "99"],
            "max_in_progress",
        ),
        ("checkpoint = \"missing.pth\"\n", &[], "missing.pth"),
    ];
    for (i, (body, flags, field)) in cases.into_iter().enumerate() {
        let file = dir.join(format!("bad{i}.toml"));
        std::fs::write(&file, format!("ipc_prefix = \"{prefix}\"\n{body}")).expect("write");
        let mut args = vec!["--config", file.to_str().expect("utf-8")];
        args.extend_from_slice(flags);
        let out = check_config(&args);
        let err = text(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{body}: {err}");
        assert!(err.contains(field), "{body}: {err}");
        assert!(out.stdout.is_empty(), "{body}: {}", text(&out.stdout));
    }
    // A checkpoint that is not one: refused without loading it.
    let garbage = dir.join("garbage.pth");
    std::fs::write(&garbage, b"not a checkpoint").expect("write");
    let out = check_config(&[
        "--checkpoint",
        garbage.to_str().expect("utf-8"),
        "--ipc-prefix",
        &prefix,
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        text(&out.stderr).contains("garbage.pth"),
        "{}",
        text(&out.stderr)
    );
    assert_eq!(ipc_files(&prefix), Vec::<String>::new());
    std::fs::remove_dir_all(&dir).expect("cleanup");
}

/// Starts a classical daemon with small limits in `prefix`, its stderr on
/// `stderr`, with `env` added.
fn start_logging(prefix: &str, stderr: Stdio, env: &[(&str, &str)]) -> Child {
    let mut cmd = Command::new(s2m2d_bin());
    cmd.args([
        "--ipc-prefix",
        prefix,
        "--max-clients",
        "1",
        "--max-frame",
        "64x64",
        "--log",
        "info",
    ])
    .env_remove("NO_COLOR")
    .env_remove("JOURNAL_STREAM")
    .stdin(Stdio::null())
    .stdout(Stdio::null())
    .stderr(stderr);
    for (k, v) in env {
        cmd.env(k, v);
    }
    cmd.spawn().expect("s2m2d starts")
}

/// Reads `log` until the daemon's "serving" line, then stops the daemon
/// (SIGTERM), reads the rest and cleans the prefix: everything it wrote.
fn log_until_serving(mut child: Child, log: impl Read, prefix: &str) -> String {
    let mut reader = BufReader::new(log);
    let mut all = Vec::new();
    loop {
        let mut line = Vec::new();
        let n = reader.read_until(b'\n', &mut line).unwrap_or(0);
        all.extend_from_slice(&line);
        let l = String::from_utf8_lossy(&line);
        if n == 0 || (l.contains("serving") && !l.contains("without traces")) {
            break;
        }
    }
    // The daemon has iceoryx2 install its SIGTERM handler before it opens
    // its services: by "serving" a SIGTERM must stop it in order.
    assert!(
        catches_sigterm(child.id()),
        "s2m2d logged serving before it caught SIGTERM"
    );
    s2m2_tests::daemon::signal(child.id(), libc::SIGTERM);
    // The rest, up to the end of the stream (the daemon has exited).
    let _ = reader.read_to_end(&mut all);
    let status = child.wait().expect("reaped");
    remove_prefix_files(prefix);
    let text = String::from_utf8_lossy(&all).into_owned();
    assert!(text.contains("serving"), "never served:\n{text}");
    assert_eq!(status.code(), Some(0), "{text}");
    text
}

/// Whether process `pid` has a handler for SIGTERM (`SigCgt` in its
/// /proc status).
fn catches_sigterm(pid: u32) -> bool {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("SigCgt:"))
        .and_then(|m| u64::from_str_radix(m.trim(), 16).ok())
        .is_some_and(|mask| mask & (1 << (libc::SIGTERM - 1)) != 0)
}

/// The tracing line with "serving".
fn serving_line(log: &str) -> &str {
    log.lines()
        .find(|l| l.contains("serving") && l.contains("INFO"))
        .unwrap_or_else(|| panic!("no serving line in\n{log}"))
}

#[test]
fn the_log_on_a_pipe_has_no_colours_and_time_stamps() {
    let prefix = unique_prefix("logpipe");
    let mut child = start_logging(&prefix, Stdio::piped(), &[]);
    let pipe = child.stderr.take().expect("stderr pipe");
    let log = log_until_serving(child, pipe, &prefix);
    assert!(!log.contains('\x1b'), "ANSI escape on a pipe:\n{log:?}");
    let serving = serving_line(&log);
    assert!(
        serving.starts_with(|c: char| c.is_ascii_digit()),
        "a time stamp first: {serving}"
    );
}

/// A pipe and its write end's device and inode (what systemd puts in
/// `JOURNAL_STREAM` for the journal's socket).
fn pipe_with_identity() -> (std::io::PipeReader, std::io::PipeWriter, String) {
    let (r, w) = std::io::pipe().expect("pipe");
    let fd: OwnedFd = w.as_fd().try_clone_to_owned().expect("dup");
    let meta = std::fs::File::from(fd).metadata().expect("fstat");
    (r, w, format!("{}:{}", meta.dev(), meta.ino()))
}

#[test]
fn on_the_journal_stream_the_log_has_priorities_and_no_time_stamps() {
    let prefix = unique_prefix("logjournal");
    let (r, w, identity) = pipe_with_identity();
    let child = start_logging(&prefix, Stdio::from(w), &[("JOURNAL_STREAM", &identity)]);
    let log = log_until_serving(child, r, &prefix);
    assert!(!log.contains('\x1b'), "{log:?}");
    let serving = serving_line(&log);
    assert!(
        serving.starts_with("<6>") && serving["<6>".len()..].trim_start().starts_with("INFO"),
        "priority, then the level, no time: {serving}"
    );

    // JOURNAL_STREAM naming another stream (inherited, stderr redirected):
    // an ordinary log.
    let prefix = unique_prefix("logjournalx");
    let (r, w, _) = pipe_with_identity();
    let (_, _, other) = pipe_with_identity();
    let child = start_logging(&prefix, Stdio::from(w), &[("JOURNAL_STREAM", &other)]);
    let log = log_until_serving(child, r, &prefix);
    let serving = serving_line(&log);
    assert!(
        serving.starts_with(|c: char| c.is_ascii_digit()),
        "{serving}"
    );
}

/// A pseudo-terminal: (master, slave).
fn pty() -> (std::fs::File, OwnedFd) {
    use std::os::fd::FromRawFd;
    let (mut master, mut slave) = (-1, -1);
    // SAFETY: openpty writes two fresh descriptors into the given ints; the
    // name, termios and window size pointers may be null.
    let rc = unsafe {
        libc::openpty(
            &mut master,
            &mut slave,
            std::ptr::null_mut(),
            std::ptr::null(),
            std::ptr::null(),
        )
    };
    assert_eq!(rc, 0, "openpty: {}", std::io::Error::last_os_error());
    // Not inherited by the children other tests spawn meanwhile, or the
    // master would not see the end when the daemon exits.
    for fd in [master, slave] {
        // SAFETY: fcntl on a descriptor this function owns.
        let rc = unsafe { libc::fcntl(fd, libc::F_SETFD, libc::FD_CLOEXEC) };
        assert_eq!(rc, 0, "fcntl: {}", std::io::Error::last_os_error());
    }
    // SAFETY: both descriptors were just opened and are owned by nobody else.
    unsafe {
        (
            std::fs::File::from_raw_fd(master),
            OwnedFd::from_raw_fd(slave),
        )
    }
}

/// What the daemon writes to a terminal: (with colours allowed, with NO_COLOR=1).
#[test]
fn on_a_terminal_the_log_has_colours_unless_no_color() {
    for (name, env, colours) in [
        ("logtty", &[][..], true),
        ("logttync", &[("NO_COLOR", "1")][..], false),
    ] {
        let prefix = unique_prefix(name);
        let (master, slave) = pty();
        let child = start_logging(&prefix, Stdio::from(slave), env);
        // Our copy of the slave went into the child's Stdio and was closed
        // after the spawn: the master reads EOF (EIO) once the daemon exits.
        let log = log_until_serving(child, master, &prefix);
        assert_eq!(log.contains('\x1b'), colours, "{name}: {log:?}");
    }
}
