//! Place classes by grid partition of the workspace (paper C section 3, after Kim et al. 2019).
//!
//! The bird's-eye workspace is the axis-aligned rectangle `[min_a, max_a] x [min_b, max_b]` of
//! two ground-plane coordinates (for the synthetic world: east `x` and north `z`). It is cut into
//! `cols x rows` equal cells (10 x 10 in the paper); cell `(c, r)` is class `r * cols + c`, with
//! `c` counted along the first axis and `r` along the second. Points on the far edge belong to the
//! last cell; points outside the rectangle have no class. Classes therefore stand for regions,
//! not views: one class holds every heading and every condition seen inside its cell, which is
//! the intra-class variation paper C's figure 2 shows.

use super::ContinualError;
use serde::{Deserialize, Serialize};

/// A `cols x rows` grid over a rectangle of the ground plane.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct GridPartition {
    /// Lower corner `(a, b)` of the workspace, metres.
    pub min: [f64; 2],
    /// Upper corner `(a, b)` of the workspace, metres.
    pub max: [f64; 2],
    /// Cells along the first axis.
    pub cols: usize,
    /// Cells along the second axis.
    pub rows: usize,
}

impl GridPartition {
    /// A grid over an explicit rectangle.
    ///
    /// # Errors
    /// [`ContinualError::InvalidConfig`] if the rectangle is empty or not finite, or a cell count
    /// is zero.
    pub fn new(
        min: [f64; 2],
        max: [f64; 2],
        cols: usize,
        rows: usize,
    ) -> Result<Self, ContinualError> {
        let finite = min.iter().chain(max.iter()).all(|v| v.is_finite());
        if !finite || max[0] <= min[0] || max[1] <= min[1] || cols == 0 || rows == 0 {
            return Err(ContinualError::InvalidConfig(format!(
                "grid over [{:?}, {:?}] with {cols} x {rows} cells is empty",
                min, max
            )));
        }
        Ok(Self {
            min,
            max,
            cols,
            rows,
        })
    }

    /// The grid over the bounding box of `positions` (the bird's-eye ground-truth positions of all
    /// sessions).
    ///
    /// # Errors
    /// [`ContinualError::InvalidConfig`] if there are no finite positions or they span a zero
    /// extent along an axis.
    pub fn covering<'a>(
        positions: impl IntoIterator<Item = &'a [f64; 2]>,
        cols: usize,
        rows: usize,
    ) -> Result<Self, ContinualError> {
        let mut min = [f64::INFINITY; 2];
        let mut max = [f64::NEG_INFINITY; 2];
        for p in positions {
            if p[0].is_finite() && p[1].is_finite() {
                for k in 0..2 {
                    min[k] = min[k].min(p[k]);
                    max[k] = max[k].max(p[k]);
                }
            }
        }
        Self::new(min, max, cols, rows)
    }

    /// Number of classes `cols * rows`.
    pub fn num_classes(&self) -> usize {
        self.cols * self.rows
    }

    /// Class of a ground-plane position, `None` outside the workspace (or for NaN).
    pub fn class_of(&self, p: [f64; 2]) -> Option<usize> {
        let cell = |v: f64, lo: f64, hi: f64, n: usize| -> Option<usize> {
            if !(v >= lo && v <= hi) {
                return None;
            }
            let t = (v - lo) / (hi - lo) * n as f64;
            Some((t.floor() as usize).min(n - 1))
        };
        let c = cell(p[0], self.min[0], self.max[0], self.cols)?;
        let r = cell(p[1], self.min[1], self.max[1], self.rows)?;
        Some(r * self.cols + c)
    }

    /// Centre of a class's cell, `None` for an out-of-range class.
    pub fn center(&self, class: usize) -> Option<[f64; 2]> {
        if class >= self.num_classes() {
            return None;
        }
        let (c, r) = (class % self.cols, class / self.cols);
        let w = (self.max[0] - self.min[0]) / self.cols as f64;
        let h = (self.max[1] - self.min[1]) / self.rows as f64;
        Some([
            self.min[0] + (c as f64 + 0.5) * w,
            self.min[1] + (r as f64 + 0.5) * h,
        ])
    }
}
