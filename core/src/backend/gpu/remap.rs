//! Rectification on the device: a raw pair is uploaded as it is, sampled
//! through its rig's remap tables (kept on the device from one frame to the
//! next), and the network input is built from the rectified pixels there,
//! blurred border cells included. The host only checks sizes.

use std::sync::{Arc, Mutex};

use super::backend::{GpuBackend, GpuTensor};
use super::device::GpuError;
use super::kernels::{BORDER_CELLS, Bind, Params, REMAP};
use super::ops::{PrepareSource, groups_for, order_code};
use crate::backend::BackendError;
use crate::depth::rectify::{RectifyError, RemapTable};
use crate::input::ImageView;
use crate::padding::{PaddedLayout, pool_ranges};

/// Remap tables kept on the device. Rigs are few and live as long as the
/// daemon; a ninth table replaces the one used longest ago.
const CACHED_TABLES: usize = 8;

/// Device copies of remap tables, most recently used last. Holding the
/// table's `Arc` keeps its address from being reused by another table.
#[derive(Default)]
pub(crate) struct RemapCache(Mutex<Vec<(Arc<RemapTable>, Arc<wgpu::Buffer>)>>);

impl std::fmt::Debug for RemapCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let n = self.0.lock().map_or(0, |v| v.len());
        write!(f, "RemapCache({n} tables)")
    }
}

impl GpuBackend {
    /// How many remap tables are held on the device (each 8 bytes a pixel).
    pub fn device_remap_tables(&self) -> usize {
        self.remaps.0.lock().map_or(0, |v| v.len())
    }

    /// `table`'s positions on the device, interleaved `(x, y)`: uploaded
    /// on first use, then kept.
    fn device_table(&self, table: &Arc<RemapTable>) -> Result<Arc<wgpu::Buffer>, GpuError> {
        let mut cache = self
            .remaps
            .0
            .lock()
            .map_err(|_| GpuError::Operation("remap cache poisoned".into()))?;
        if let Some(i) = cache.iter().position(|(t, _)| Arc::ptr_eq(t, table)) {
            let entry = cache.remove(i);
            let buffer = Arc::clone(&entry.1);
            cache.push(entry);
            return Ok(buffer);
        }
        let xy: Vec<[f32; 2]> = table
            .map_x
            .iter()
            .zip(&table.map_y)
            .map(|(&x, &y)| [x, y])
            .collect();
        let buffer = Arc::new(self.constant(&xy)?);
        if cache.len() >= CACHED_TABLES {
            cache.remove(0);
        }
        cache.push((Arc::clone(table), Arc::clone(&buffer)));
        Ok(buffer)
    }

    /// The network input of a raw pair rectified on the device; `None` when
    /// an image or a table is beyond one binding (the caller remaps on the
    /// host then).
    pub(super) fn remapped_input(
        &self,
        left: ImageView<'_>,
        right: ImageView<'_>,
        maps: [&Arc<RemapTable>; 2],
        layout: &PaddedLayout,
    ) -> Result<Option<GpuTensor>, BackendError> {
        let [lt, rt] = maps;
        let (w, h) = (lt.width, lt.height);
        if (rt.width, rt.height) != (w, h) {
            return Err(RectifyError::PairSize {
                left: (w, h),
                right: (rt.width, rt.height),
            }
            .into());
        }
        if (layout.width, layout.height) != (w, h) {
            return Err(BackendError::Shape(format!(
                "layout for {}x{}, remap tables for {w}x{h}",
                layout.width, layout.height
            )));
        }
        let n = w * h;
        for t in maps {
            if t.map_x.len() != n || t.map_y.len() != n {
                return Err(RectifyError::TableLength {
                    width: w,
                    height: h,
                    expected: n,
                    got: t.map_x.len().min(t.map_y.len()),
                }
                .into());
            }
        }
        let (wp, hp) = (layout.padded_width, layout.padded_height);
        let per_image = 3 * hp * wp;
        let fits = |bytes: usize| (bytes as u64) <= self.limit();
        // Bytes of each view up to the end of its last row.
        let mut used = [0; 2];
        for (u, view) in used.iter_mut().zip([left, right]) {
            view.check().map_err(RectifyError::from)?;
            let bpp = view.format.bytes_per_pixel();
            *u = (view.height - 1) * view.row_stride + view.width * bpp;
            if !fits(*u) || !fits(8 * n) || !fits(n * bpp) || !fits(4 * per_image) {
                return Ok(None);
            }
        }
        let out = self.alloc([2, 3, hp, wp])?;
        if self.window(&out, per_image, per_image).1 != 0 {
            // The second image's window is not at an aligned offset.
            return Ok(None);
        }
        // The cells' pooling blocks, rows then columns.
        let ny = (h / 32).max(1);
        let nx = (w / 32).max(1);
        let ranges: Vec<u32> = pool_ranges(hp, ny)
            .into_iter()
            .chain(pool_ranges(wp, nx))
            .flat_map(|(a, b)| [a as u32, b as u32])
            .collect();
        let ranges_bytes = (4 * ranges.len()) as u64;
        let ranges = self.constant(&ranges)?;
        for (img, (view, table)) in [(left, lt), (right, rt)].into_iter().enumerate() {
            let bpp = view.format.bytes_per_pixel();
            let used = used[img];
            let raw = self.upload_bytes(&view.data[..used])?;
            let table = self.device_table(table)?;
            let out_bytes = n * bpp;
            let words = out_bytes.div_ceil(4);
            let rectified = self.alloc([1, 1, 1, words])?;
            let rectified_bind = Bind::start(rectified.buffer(), (words * 4) as u64);
            self.dispatch(
                REMAP,
                &[],
                &[
                    Bind::start(raw.get(), used.next_multiple_of(4) as u64),
                    Bind::start(&table, (8 * n) as u64),
                    rectified_bind,
                ],
                Params::new()
                    .u(view.width)
                    .u(view.height)
                    .u(view.row_stride)
                    .u(bpp)
                    .u(out_bytes),
                groups_for(words),
            )?;
            let cells = self.alloc([1, 3, ny, nx])?;
            if !layout.is_identity() {
                self.dispatch(
                    BORDER_CELLS,
                    &[],
                    &[
                        Bind::start(rectified.buffer(), (words * 4) as u64),
                        Bind::start(&ranges, ranges_bytes),
                        Bind::start(cells.buffer(), (3 * ny * nx * 4) as u64),
                    ],
                    Params::new()
                        .u(w)
                        .u(h)
                        .u(w * bpp)
                        .u(order_code(view.format))
                        .u(layout.left)
                        .u(layout.top)
                        .u(ny)
                        .u(nx),
                    groups_for(3 * ny * nx),
                )?;
            }
            let (out_bind, _) = self.window(&out, img * per_image, per_image);
            self.prepare_image(
                PrepareSource {
                    pixels: Bind::start(rectified.buffer(), (words * 4) as u64),
                    width: w,
                    height: h,
                    stride: w * bpp,
                    order: view.format,
                },
                Bind::start(cells.buffer(), (3 * ny * nx * 4) as u64),
                (ny, nx),
                out_bind,
                layout,
            )?;
        }
        Ok(Some(out))
    }
}
