//! What a local process holds, read from `/proc` and `/dev/shm`: how soak
//! runs and crash-loop tests tell whether the daemon leaks.

use serde::Serialize;

/// File descriptors, shared-memory mappings, segment files and RSS of one
/// process.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct ProcessResources {
    /// Open file descriptors (`/proc/<pid>/fd`).
    pub fds: usize,
    /// Distinct files under `/dev/shm` the process maps.
    pub shm_mappings: usize,
    /// Files in `/dev/shm` whose names start with the prefix asked for.
    pub shm_files: usize,
    /// Resident set size, KiB: with the pages of mapped shared memory the
    /// process has touched, which come and go with its clients' segments.
    pub rss_kib: u64,
    /// The anonymous part of the RSS (`RssAnon`), KiB: the heap and stacks,
    /// without file-backed and shared pages. A leak shows here.
    pub anon_kib: u64,
}

/// Why [`ProcessResources::read`] failed.
#[derive(Debug, thiserror::Error)]
#[error("cannot read {path} (the process must run on this host, as this user): {source}")]
pub struct ResourcesError {
    /// The `/proc` file or folder that could not be read.
    pub path: String,
    #[source]
    pub source: std::io::Error,
}

impl ProcessResources {
    /// Reads what process `pid` holds; `shm_files` counts the files of
    /// `prefix` in `/dev/shm`.
    pub fn read(pid: u32, prefix: &str) -> Result<ProcessResources, ResourcesError> {
        let at = |what: &str| format!("/proc/{pid}/{what}");
        let err = |path: String| move |source| ResourcesError { path, source };
        let fds = std::fs::read_dir(at("fd")).map_err(err(at("fd")))?.count();
        let maps = std::fs::read_to_string(at("maps")).map_err(err(at("maps")))?;
        let mut mapped: Vec<&str> = maps
            .lines()
            .filter_map(|l| l.split_whitespace().nth(5))
            .filter(|f| f.starts_with("/dev/shm/"))
            .collect();
        mapped.sort_unstable();
        mapped.dedup();
        let status = std::fs::read_to_string(at("status")).map_err(err(at("status")))?;
        let kib = |field: &str| {
            status
                .lines()
                .find_map(|l| l.strip_prefix(field))
                .and_then(|v| v.split_whitespace().next())
                .and_then(|v| v.parse().ok())
                .unwrap_or(0)
        };
        let (rss_kib, anon_kib) = (kib("VmRSS:"), kib("RssAnon:"));
        let shm_files = std::fs::read_dir("/dev/shm")
            .map(|d| {
                d.filter_map(Result::ok)
                    .filter(|e| e.file_name().to_string_lossy().starts_with(prefix))
                    .count()
            })
            .unwrap_or(0);
        Ok(ProcessResources {
            fds,
            shm_mappings: mapped.len(),
            shm_files,
            rss_kib,
            anon_kib,
        })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn an_opened_file_and_a_mapped_segment_are_counted() {
        let pid = std::process::id();
        let prefix = format!("s2m2res{pid}_");
        let before = ProcessResources::read(pid, &prefix).unwrap();
        assert!(before.fds >= 3 && before.rss_kib > 0, "{before:?}");
        assert!(
            before.anon_kib > 0 && before.anon_kib <= before.rss_kib,
            "{before:?}"
        );
        let path = format!("/dev/shm/{prefix}seg");
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(true)
            .open(&path)
            .unwrap();
        file.set_len(4096).unwrap();
        // SAFETY: a private 4 KiB mapping of a file only this test uses.
        let map = unsafe { memmap_for_test(&file) };
        let during = ProcessResources::read(pid, &prefix).unwrap();
        unsafe { libc::munmap(map, 4096) };
        drop(file);
        std::fs::remove_file(&path).unwrap();
        let after = ProcessResources::read(pid, &prefix).unwrap();
        assert_eq!(during.shm_files, before.shm_files + 1);
        assert_eq!(during.shm_mappings, before.shm_mappings + 1);
        assert!(during.fds > before.fds, "{before:?} {during:?}");
        assert_eq!(
            (after.shm_files, after.shm_mappings),
            (before.shm_files, before.shm_mappings)
        );
        assert!(ProcessResources::read(u32::MAX, &prefix).is_err());
    }

    unsafe fn memmap_for_test(file: &std::fs::File) -> *mut libc::c_void {
        use std::os::fd::AsRawFd;
        let p = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                4096,
                libc::PROT_READ,
                libc::MAP_SHARED,
                file.as_raw_fd(),
                0,
            )
        };
        assert_ne!(p, libc::MAP_FAILED);
        p
    }
}
