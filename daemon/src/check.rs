//! `s2m2d --check-config`: what a start with this configuration would
//! serve and reserve, without starting (no iceoryx2 node, no shared memory,
//! no model loaded).

use std::fmt::Write as _;
use std::io::Read as _;
use std::path::{Path, PathBuf};

use crate::config::{Backend, DaemonConfig, Origins};
use crate::shm::ShmTotals;

/// Why the check failed where a start would have failed too.
#[derive(Debug, thiserror::Error)]
pub enum CheckError {
    /// The checkpoint cannot be read, or is not a file of a known format.
    #[error("checkpoint {}: {reason}", path.display())]
    Checkpoint {
        /// The configured path.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// The configuration could not be written as TOML.
    #[error("cannot write the configuration as TOML: {0}")]
    Toml(#[from] toml::ser::Error),
    /// A rig's calibration cannot be read or rectified.
    #[error(transparent)]
    Rig(#[from] crate::rigs::RigError),
}

/// What a checkpoint file looks like from its first bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CheckpointKind {
    /// A zip archive: a PyTorch `.pth`.
    Pth,
    /// An 8-byte header length and a JSON header: `.safetensors`.
    Safetensors,
}

impl CheckpointKind {
    /// In words.
    pub const fn describe(self) -> &'static str {
        match self {
            CheckpointKind::Pth => "a PyTorch .pth archive",
            CheckpointKind::Safetensors => "a safetensors file",
        }
    }
}

/// A checkpoint that exists, is a readable regular file and starts like one
/// of the two formats the loader reads (told apart by content, as
/// `s2m2_core::checkpoint::load_tensors` does); its kind and size. The
/// tensors are not read: a file damaged beyond its first bytes passes here
/// and fails at start.
pub fn probe_checkpoint(path: &Path) -> Result<(CheckpointKind, u64), CheckError> {
    let fail = |reason: String| CheckError::Checkpoint {
        path: path.to_path_buf(),
        reason,
    };
    let mut file = std::fs::File::open(path).map_err(|e| fail(e.to_string()))?;
    let meta = file.metadata().map_err(|e| fail(e.to_string()))?;
    if !meta.is_file() {
        return Err(fail("not a regular file".to_owned()));
    }
    let mut head = [0u8; 9];
    let mut got = 0;
    while got < head.len() {
        match file.read(&mut head[got..]) {
            Ok(0) => break,
            Ok(n) => got += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(fail(e.to_string())),
        }
    }
    let head = &head[..got];
    if head.is_empty() {
        return Err(fail("the file is empty".to_owned()));
    }
    let kind = if head.starts_with(b"PK\x03\x04") {
        CheckpointKind::Pth
    } else if head.get(8) == Some(&b'{') {
        CheckpointKind::Safetensors
    } else {
        return Err(fail(
            "neither a zip archive (.pth) nor a safetensors file".to_owned(),
        ));
    };
    Ok((kind, meta.len()))
}

/// What the daemon would serve, besides its configuration.
#[derive(Debug, Clone, Default)]
pub struct RunMode {
    /// `--config`, when given.
    pub config_file: Option<PathBuf>,
    /// `--transport-only`.
    pub transport_only: bool,
    /// `--test-hold-dir`.
    pub test_hold_dir: Option<PathBuf>,
}

/// The report `s2m2d --check-config` prints: the effective configuration
/// as TOML (a configuration file itself: every other line is a comment),
/// the engine it would serve, and the shared memory its limits allow.
///
/// `dev_shm_bytes` is the size of /dev/shm, when known. A relative
/// `checkpoint` is written as an absolute path (the same file the daemon
/// would open from its working directory).
pub fn report(
    config: &DaemonConfig,
    origins: &Origins,
    mode: &RunMode,
    dev_shm_bytes: Option<u64>,
) -> Result<String, CheckError> {
    let checkpoint = match &config.checkpoint {
        Some(path) => Some((path, probe_checkpoint(path)?)),
        None => None,
    };
    let mut shown = config.clone();
    if let Some(path) = &mut shown.checkpoint {
        *path = std::fs::canonicalize(&*path)
            .or_else(|_| std::path::absolute(&*path))
            .unwrap_or_else(|_| path.clone());
    }

    let mut out = String::new();
    let from = match &mode.config_file {
        Some(f) => format!("{}, the flags and the defaults", f.display()),
        None => "the flags and the defaults (no --config)".to_owned(),
    };
    let _ = writeln!(
        out,
        "# s2m2d --check-config: the configuration is valid.\n\
         # Effective values, from {from};\n\
         # the comment after each says where it came from."
    );
    out.push_str(&shown.effective_toml(origins)?);

    out.push_str("\n# Engine:\n");
    let paths = config.classical_paths;
    match (&shown.checkpoint, checkpoint) {
        (Some(path), Some((_, (kind, bytes)))) => {
            let mut device = format!("backend {}", config.backend);
            if !config.adapter.is_empty() {
                let _ = write!(device, ", adapter {:?}", config.adapter);
            }
            if config.f16 {
                device.push_str(", f16");
            }
            if config.backend == Backend::Auto {
                device.push_str(" (wgpu on a hardware GPU if there is one, else the CPU)");
            }
            let _ = writeln!(
                out,
                "#   the network from\n\
                 #     {}\n\
                 #   ({}, {:.1} MiB; the model's size shows when it loads)\n\
                 #   on {device};\n\
                 #   and the classical engine ({paths} paths, CPU) for requests that ask for it\n\
                 #   and for deadline fallbacks.",
                path.display(),
                kind.describe(),
                bytes as f64 / (1024.0 * 1024.0),
            );
        }
        _ => {
            let _ = writeln!(
                out,
                "#   no checkpoint: the classical engine (census + semi-global matching,\n\
                 #   {paths} paths, CPU) answers every request."
            );
            if config.backend != Backend::Auto || !config.adapter.is_empty() || config.f16 {
                out.push_str("#   backend, adapter and f16 are unused without a checkpoint.\n");
            }
        }
    }
    if mode.transport_only {
        out.push_str("#   TRANSPORT-ONLY: the network would not run, planes are zero.\n");
    }
    if let Some(dir) = &mode.test_hold_dir {
        let _ = writeln!(
            out,
            "#   TEST HOLD: requests would wait while {} exists.",
            dir.join(crate::engine::HOLD_FILE_NAME).display()
        );
    }
    let _ = writeln!(
        out,
        "#   services {:?}, ipc prefix {:?}.",
        s2m2_schemas::request_service_name(&config.service_name),
        config.ipc_prefix
    );

    if !config.rigs.is_empty() {
        out.push_str("\n# Rigs (a request's `rig` names the id):\n");
        for rig in crate::rigs::Rigs::load(&config.rigs)?.iter() {
            let size = rig
                .size
                .map_or_else(|| "any size".to_owned(), |(w, h)| format!("{w}x{h}"));
            let kind = if rig.rectifies() {
                "raw calibration: pairs are rectified first"
            } else {
                "rectified pairs"
            };
            let d = &rig.depth;
            let _ = writeln!(
                out,
                "#   {} {:?}: {kind}, {size}; f = {:.2} px, baseline {:.4} m, doffs {:.2} px, \
                 depth where confidence >= {}",
                rig.id, rig.name, d.focal_px, d.baseline_m, d.doffs, rig.min_confidence
            );
        }
    }
    let _ = writeln!(
        out,
        "\n# Shared memory in /dev/shm (files starting with {:?}) these limits allow, at most:",
        config.ipc_prefix
    );
    for line in ShmTotals::for_config(config).report_lines(dev_shm_bytes) {
        out.push_str(&line);
        out.push('\n');
    }
    Ok(out)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("s2m2d-check-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn the_probe_tells_the_formats_apart_and_refuses_the_rest() {
        let dir = tmp("probe");
        let write = |name: &str, bytes: &[u8]| {
            let p = dir.join(name);
            std::fs::write(&p, bytes).unwrap();
            p
        };
        let pth = write("a.pth", b"PK\x03\x04rest");
        assert_eq!(probe_checkpoint(&pth).unwrap(), (CheckpointKind::Pth, 8));
        let st = write("a.safetensors", b"\x02\0\0\0\0\0\0\0{}");
        assert_eq!(
            probe_checkpoint(&st).unwrap().0,
            CheckpointKind::Safetensors
        );
        for (name, bytes, why) in [
            ("empty.pth", &b""[..], "empty"),
            ("text.pth", &b"not a checkpoint"[..], "neither"),
        ] {
            let e = probe_checkpoint(&write(name, bytes))
                .unwrap_err()
                .to_string();
            assert!(e.contains(name) && e.contains(why), "{e}");
        }
        let e = probe_checkpoint(&dir.join("missing.pth"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing.pth"), "{e}");
        let e = probe_checkpoint(&dir).unwrap_err().to_string();
        assert!(e.contains("not a regular file"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_report_is_a_configuration_that_reads_back_to_the_same_values() {
        let dir = tmp("report");
        let ckpt = dir.join("m.pth");
        std::fs::write(&ckpt, b"PK\x03\x04").unwrap();
        let mut config = DaemonConfig::new(&ckpt);
        config.max_clients = 3;
        config.streams.push(crate::config::StreamConfig {
            name: "front.cam".into(),
            max_subscribers: 2,
        });
        config.validate().unwrap();
        let text = report(
            &config,
            &Origins::default(),
            &RunMode::default(),
            Some(1 << 30),
        )
        .unwrap();
        let back = DaemonConfig::from_toml_str(&text).unwrap();
        let mut want = config.clone();
        want.checkpoint = Some(std::fs::canonicalize(&ckpt).unwrap());
        assert_eq!(back, want, "{text}");
        assert!(text.contains("a PyTorch .pth archive"), "{text}");
        assert!(
            text.contains("stream_reserved_bytes.\"front.cam\""),
            "{text}"
        );
        let classical = report(
            &DaemonConfig::classical(),
            &Origins::default(),
            &RunMode::default(),
            None,
        )
        .unwrap();
        assert!(classical.contains("no checkpoint"), "{classical}");
        assert!(classical.contains("# checkpoint: none"), "{classical}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
