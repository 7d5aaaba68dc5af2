//! Helpers of the access-control tests: the files of a prefix with their
//! modes, and running a program as another Unix user.

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::process::Command;

/// The user id the tests run "another user's" processes as (`nobody`).
pub const OTHER_UID: u32 = 65534;

/// A file of an iceoryx2 prefix with its mode bits and owner.
#[derive(Debug, Clone)]
pub struct PrefixFile {
    pub path: PathBuf,
    /// `st_mode & 0o7777`.
    pub mode: u32,
    pub uid: u32,
    /// Apparent size (`st_size`).
    pub size: u64,
    /// Bytes allocated (`st_blocks · 512`).
    pub allocated: u64,
    pub is_dir: bool,
}

fn describe(path: &Path) -> Option<PrefixFile> {
    let m = std::fs::symlink_metadata(path).ok()?;
    Some(PrefixFile {
        path: path.to_path_buf(),
        mode: m.permissions().mode() & 0o7777,
        uid: m.uid(),
        size: m.size(),
        allocated: m.blocks() * 512,
        is_dir: m.is_dir(),
    })
}

/// Every file of `prefix` in /dev/shm and under iceoryx2's folder
/// /tmp/iceoryx2 (recursively, files whose name starts with `prefix`), and
/// every folder under /tmp/iceoryx2 that holds one of them (the folder
/// itself included), sorted by path.
pub fn prefix_files(prefix: &str) -> Vec<PrefixFile> {
    let mut out = Vec::new();
    if let Ok(entries) = std::fs::read_dir("/dev/shm") {
        for e in entries.flatten() {
            if e.file_name().to_string_lossy().starts_with(prefix) {
                out.extend(describe(&e.path()));
            }
        }
    }
    fn walk(dir: &Path, prefix: &str, out: &mut Vec<PrefixFile>) -> bool {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return false;
        };
        let mut any = false;
        for e in entries.flatten() {
            let path = e.path();
            if path.is_dir() {
                any |= walk(&path, prefix, out);
            } else if e.file_name().to_string_lossy().starts_with(prefix) {
                out.extend(describe(&path));
                any = true;
            }
        }
        if any {
            out.extend(describe(dir));
        }
        any
    }
    walk(Path::new("/tmp/iceoryx2"), prefix, &mut out);
    out.sort_by(|a, b| a.path.cmp(&b.path));
    out
}

/// Whether this process can run programs as another user: it is root and
/// `setpriv` is on the `PATH`. `Err` says why not.
pub fn can_run_as_other_user() -> Result<(), String> {
    // SAFETY: geteuid(2) has no preconditions and touches no memory.
    let euid = unsafe { libc::geteuid() };
    if euid != 0 {
        return Err(format!("not root (euid {euid})"));
    }
    match Command::new("setpriv").arg("--version").output() {
        Ok(o) if o.status.success() => Ok(()),
        Ok(o) => Err(format!("setpriv --version failed: {}", o.status)),
        Err(e) => Err(format!("no setpriv: {e}")),
    }
}

/// For a test that needs [`can_run_as_other_user`]: `true` when it can
/// run; otherwise prints why it skipped and returns `false`.
///
/// # Panics
/// When it cannot run and `CI` is set (CI runs as root with `setpriv`).
pub fn other_user_or_skip() -> bool {
    match can_run_as_other_user() {
        Ok(()) => true,
        Err(why) => {
            assert!(
                std::env::var_os("CI").is_none(),
                "the access-control tests need root and setpriv in CI: {why}"
            );
            println!("skipped: {why}");
            false
        }
    }
}

/// Copies `bin` into a fresh folder under the system's temporary folder
/// that every user may enter (0755), as an executable every user may run:
/// the build folder may lie where another user cannot reach it.
///
/// # Panics
/// When the copy cannot be made.
pub fn world_runnable_copy(bin: &Path, tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("{tag}bin"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("folder for the copies");
    std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o755)).expect("chmod 755");
    let name = bin.file_name().expect("a file name");
    let copy = dir.join(name);
    std::fs::copy(bin, &copy).expect("copy of the binary");
    std::fs::set_permissions(&copy, std::fs::Permissions::from_mode(0o755)).expect("chmod 755");
    copy
}

/// `program` to be run as [`OTHER_UID`] (group likewise, no supplementary
/// groups) through `setpriv`, in `/`.
pub fn as_other_user(program: &Path) -> Command {
    let mut c = Command::new("setpriv");
    c.arg(format!("--reuid={OTHER_UID}"))
        .arg(format!("--regid={OTHER_UID}"))
        .arg("--clear-groups")
        .arg("--")
        .arg(program)
        .current_dir("/")
        .env("HOME", "/nonexistent");
    c
}
