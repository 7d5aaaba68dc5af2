//! Bookkeeping as tensors are converted: the caller's progress callback, and
//! giving the memory map's pages back once their tensor has been read.
//!
//! Without the latter, every page of the file stays resident until the map is
//! dropped, so peak RSS would be twice the weights (the f32 copies plus the
//! mapped file).

use memmap2::Mmap;

use super::LoadProgress;

pub(super) struct Progress<'a> {
    callback: &'a mut dyn FnMut(LoadProgress),
    /// The mapping the loaders' byte slices point into, when there is one.
    map: Option<&'a Mmap>,
    now: LoadProgress,
}

impl<'a> Progress<'a> {
    pub(super) fn new(callback: &'a mut dyn FnMut(LoadProgress), map: Option<&'a Mmap>) -> Self {
        Self {
            callback,
            map,
            now: LoadProgress {
                bytes_done: 0,
                bytes_total: 0,
            },
        }
    }

    /// Before the first tensor: reports `0 / bytes_total`.
    pub(super) fn start(&mut self, bytes_total: u64) {
        self.now = LoadProgress {
            bytes_done: 0,
            bytes_total,
        };
        (self.callback)(self.now);
    }

    /// After one tensor of `bytes` (as stored) was converted from `source`.
    pub(super) fn tensor_done(&mut self, bytes: u64, source: &[u8]) {
        self.release(source);
        self.now.bytes_done += bytes;
        (self.callback)(self.now);
    }

    /// Drops this process's pages of `source`; a later read (a tensor sharing
    /// the storage) faults the same bytes back in from the file.
    fn release(&self, source: &[u8]) {
        #[cfg(unix)]
        if let Some(map) = self.map {
            let Some(offset) = (source.as_ptr() as usize).checked_sub(map.as_ptr() as usize) else {
                return;
            };
            if source.is_empty() || offset.saturating_add(source.len()) > map.len() {
                return;
            }
            // SAFETY: `Mmap` maps the file MAP_SHARED and read-only, so
            // MADV_DONTNEED discards no data: it unmaps the pages, and the next
            // access re-reads identical bytes from the file. Slices borrowed from
            // the map stay valid and unchanged.
            let advised = unsafe {
                map.unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, offset, source.len())
            };
            // Only a memory-use hint; loading is correct either way.
            if let Err(e) = advised {
                tracing::debug!("madvise(DONTNEED) on the checkpoint map failed: {e}");
            }
        }
        #[cfg(not(unix))]
        let _ = (self.map, source);
    }
}
