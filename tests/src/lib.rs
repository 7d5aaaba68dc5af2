//! Shared helpers of the cross-process tests.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

pub mod bridge;
pub mod daemon;
pub mod security;

/// The workspace root (the folder above this crate).
pub fn workspace_root() -> PathBuf {
    let here = Path::new(env!("CARGO_MANIFEST_DIR"));
    here.parent().unwrap_or(here).to_path_buf()
}

/// The `s2m2` binary of the `s2m2-client` package (see [`s2m2d_bin`]).
///
/// # Panics
/// When the build fails or the binary is not where cargo puts it.
pub fn s2m2_bin() -> PathBuf {
    match built_bins() {
        Ok(bins) => bins.s2m2.clone(),
        Err(e) => panic!("{e}"),
    }
}

/// The `s2m2d` binary of the `s2m2-daemon` package.
///
/// Both binaries come from one `cargo build` per test process, with the
/// profile of the running test, into the folder the test binary was built
/// in (`<target>/<profile>/`, where `<target>` is `CARGO_TARGET_DIR` or the
/// workspace's `target`). That build selects this package too, so that its
/// features are resolved as for this package's tests and the libraries the
/// test build compiled are reused (see `Cargo.toml`): only the two binaries
/// themselves are compiled, once, and after that the build is a no-op.
///
/// # Panics
/// When the build fails or the binary is not where cargo puts it.
pub fn s2m2d_bin() -> PathBuf {
    match built_bins() {
        Ok(bins) => bins.s2m2d.clone(),
        Err(e) => panic!("{e}"),
    }
}

/// The `s2m2-bridge` binary of the `s2m2-daemon` package (built with the
/// `zenoh` feature this package turns on; see [`s2m2d_bin`]).
///
/// # Panics
/// When the build fails or the binary is not where cargo puts it.
pub fn bridge_bin() -> PathBuf {
    match built_bins() {
        Ok(bins) => bins.bridge.clone(),
        Err(e) => panic!("{e}"),
    }
}

/// The binaries the process tests run.
#[derive(Debug)]
struct Bins {
    s2m2: PathBuf,
    s2m2d: PathBuf,
    bridge: PathBuf,
}

fn built_bins() -> &'static Result<Bins, String> {
    static BINS: OnceLock<Result<Bins, String>> = OnceLock::new();
    BINS.get_or_init(build_bins)
}

/// Builds `s2m2d` and `s2m2` in one cargo run and returns their paths.
fn build_bins() -> Result<Bins, String> {
    let (profile, out_dir) = build_profile();
    // Same environment and configuration as the cargo running this test, so
    // the same target folder.
    let status = Command::new(env!("CARGO"))
        .current_dir(workspace_root())
        .args([
            "build",
            "--quiet",
            "-p",
            env!("CARGO_PKG_NAME"),
            "-p",
            "s2m2-daemon",
            "-p",
            "s2m2-client",
            "--bins",
            "--profile",
            &profile,
        ])
        .status()
        .map_err(|e| format!("cannot run cargo to build s2m2d and s2m2: {e}"))?;
    if !status.success() {
        return Err(format!("cargo build of s2m2d and s2m2 failed: {status}"));
    }
    let path = |bin: &str| {
        let path = out_dir.join(format!("{bin}{}", std::env::consts::EXE_SUFFIX));
        if path.is_file() {
            Ok(path)
        } else {
            Err(format!(
                "built {bin}, but {} does not exist",
                path.display()
            ))
        }
    };
    Ok(Bins {
        s2m2: path("s2m2")?,
        s2m2d: path("s2m2d")?,
        bridge: path("s2m2-bridge")?,
    })
}

/// The cargo profile of the running test and the folder of its outputs.
///
/// A test binary lives in `<target>/<folder>/deps/`, where `<folder>` is
/// `debug` for the `dev` profile and the profile's name otherwise. Failing
/// that, `dev` in `$CARGO_TARGET_DIR/debug` or the workspace's `target/debug`.
fn build_profile() -> (String, PathBuf) {
    let from_exe = std::env::current_exe().ok().and_then(|exe| {
        let deps = exe.parent()?;
        (deps.file_name()? == "deps").then(|| deps.parent().map(Path::to_path_buf))?
    });
    let out_dir = from_exe.unwrap_or_else(|| {
        let target = std::env::var_os("CARGO_TARGET_DIR")
            .map(PathBuf::from)
            .map(|d| {
                if d.is_relative() {
                    workspace_root().join(d)
                } else {
                    d
                }
            })
            .unwrap_or_else(|| workspace_root().join("target"));
        target.join("debug")
    });
    let profile = match out_dir.file_name().and_then(|f| f.to_str()) {
        None | Some("debug") => "dev".to_owned(),
        Some(other) => other.to_owned(),
    };
    (profile, out_dir)
}

/// The shared test data folder: `S2M2_DATA`, else `shared/data` beside the workspace.
pub fn data_dir() -> PathBuf {
    std::env::var_os("S2M2_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace_root().join("../shared/data"))
}

/// A file of the shared test data, or `None` (after printing `skipped: …`)
/// when it is missing outside CI.
///
/// # Panics
/// When the file is missing and `CI` is set.
pub fn data_file(name: &str) -> Option<PathBuf> {
    let path = data_dir().join(name);
    if path.is_file() {
        return Some(path);
    }
    assert!(
        std::env::var_os("CI").is_none(),
        "test data {} missing (set S2M2_DATA)",
        path.display()
    );
    println!(
        "skipped: test data {} missing (set S2M2_DATA)",
        path.display()
    );
    None
}
