//! The fixed relative-position tables of the 1/32 grid attention (NETWORK.md §2).
//!
//! Only the two per-axis tables are ever built: the (hw)²·32 table `P` of the
//! reference is the sum of per-offset lookups into these.

/// Number of features per axis.
pub const FEATURES_PER_AXIS: usize = 16;

/// `torch.linspace` in float32: the first half counts up from `start`, the
/// second half down from `end`, so the middle of an odd length is not exactly 0.
pub fn linspace_f32(start: f32, end: f32, steps: usize) -> Vec<f32> {
    if steps == 1 {
        return vec![start];
    }
    let step = (end - start) / (steps - 1) as f32;
    let half = steps / 2;
    (0..steps)
        .map(|i| {
            if i < half {
                start + step * i as f32
            } else {
                end - step * (steps - 1 - i) as f32
            }
        })
        .collect()
}

/// `sin(3.1415u)/(3.1415u)`, 1 near 0 (the reference's constant, not π).
#[allow(clippy::approx_constant)]
fn sinc(u: f32) -> f32 {
    if u.abs() < 1e-6 {
        1.0
    } else {
        let a = 3.1415f32 * u;
        a.sin() / a
    }
}

/// The table of one axis of length `n`: `(2n+1) × 16`, rows L2-normalised.
pub fn axis_table(n: usize) -> Vec<f32> {
    let len = 2 * n + 1;
    let t: Vec<f32> = linspace_f32(-3.0, 3.0, len)
        .into_iter()
        .map(f32::tanh)
        .collect();
    let c = linspace_f32(-1.0, 1.0, FEATURES_PER_AXIS);
    let s = 5.0f32 / 32.0;
    let mut table = Vec::with_capacity(len * FEATURES_PER_AXIS);
    for &tl in &t {
        let row: Vec<f32> = c.iter().map(|&ck| sinc((ck - tl) / s)).collect();
        let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
        table.extend(row.iter().map(|v| v / norm));
    }
    table
}

/// The per-axis tables of an `h × w` grid.
#[derive(Clone, Debug)]
pub struct PositionTables {
    pub h: usize,
    pub w: usize,
    pub x: Vec<f32>,
    pub y: Vec<f32>,
}

impl PositionTables {
    pub fn new(h: usize, w: usize) -> Self {
        Self {
            h,
            w,
            x: axis_table(w),
            y: axis_table(h),
        }
    }

    /// `P[i, j]` for query token `i` and key token `j` (row-major tokens):
    /// 32 values. Only used by tests and the golden check; the attention
    /// never builds it.
    pub fn pair(&self, i: usize, j: usize) -> [f32; 2 * FEATURES_PER_AXIS] {
        let (yi, xi) = (i / self.w, i % self.w);
        let (yj, xj) = (j / self.w, j % self.w);
        let ix = xi + self.w - 1 - xj;
        let iy = yi + self.h - 1 - yj;
        let mut out = [0.0; 2 * FEATURES_PER_AXIS];
        for k in 0..FEATURES_PER_AXIS {
            out[k] = 0.5 * self.x[ix * FEATURES_PER_AXIS + k];
            out[FEATURES_PER_AXIS + k] = 0.5 * self.y[iy * FEATURES_PER_AXIS + k];
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linspace_matches_torch_rounding_rules() {
        let v = linspace_f32(-1.0, 1.0, 16);
        assert_eq!(v.len(), 16);
        assert_eq!(v[0], -1.0);
        assert_eq!(v[15], 1.0);
        // symmetric halves: the second half counts down from `end`
        for i in 0..8 {
            assert_eq!(v[i], -v[15 - i]);
        }
        let odd = linspace_f32(-3.0, 3.0, 9);
        assert_eq!(odd[0], -3.0);
        assert_eq!(odd[8], 3.0);
        assert!(odd[4].abs() < 1e-6);
    }

    #[test]
    fn table_rows_are_unit_length() {
        let t = axis_table(5);
        assert_eq!(t.len(), 11 * FEATURES_PER_AXIS);
        for row in t.chunks(FEATURES_PER_AXIS) {
            let n: f32 = row.iter().map(|v| v * v).sum::<f32>().sqrt();
            assert!((n - 1.0).abs() < 1e-5);
        }
    }
}
