//! Patch lookup (paper section 3.2): a labeled point, normalized to [0, 1] in the frame, names
//! the unique patch of the backbone's grid that overlaps it at that time. And the three
//! supervision targets of the paper's ablation (table "Success vs. Supervision"): the patch's
//! token, the point itself, or the whole image (the mean patch token).
//!
//! Pure kernels: no state, no I/O.

use serde::{Deserialize, Serialize};

use crate::core::error::{Error, Result};

/// Field metadata key of a token column: its [`TokenGrid`] as JSON.
pub const TOKEN_GRID_METADATA: &str = "wksp.token_grid";

/// Where a backbone's patch grid lies in the original frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TokenGrid {
    /// `[rows, cols]` of patches; patch `r * cols + c` is row `r`, column `c`.
    pub grid: [usize; 2],
    /// The covered region of the frame, normalized: `[x0, y0, x1, y1]` (`[0, 0, 1, 1]` when
    /// the backbone sees the whole frame; less after a center crop).
    pub view: [f64; 4],
}

impl TokenGrid {
    /// A grid over the whole frame.
    pub fn full(grid: [usize; 2]) -> Self {
        Self { grid, view: [0.0, 0.0, 1.0, 1.0] }
    }

    /// Number of patches.
    pub fn patches(&self) -> usize {
        self.grid[0] * self.grid[1]
    }

    /// Reads the grid from a token field's metadata.
    pub fn of_field(field: &arrow::datatypes::Field) -> Option<Self> {
        serde_json::from_str(field.metadata().get(TOKEN_GRID_METADATA)?).ok()
    }

    /// The metadata entry that [`TokenGrid::of_field`] reads.
    pub fn metadata(&self) -> (String, String) {
        (TOKEN_GRID_METADATA.to_string(), serde_json::to_string(self).unwrap_or_default())
    }
}

/// The patch under normalized point `[x, y]` (x right, y down), or `None` when the point is not
/// finite or lies outside the grid's view. A point on a patch border belongs to the patch right
/// of / below it; the frame's far edge (x or y = 1) belongs to the last patch.
pub fn patch_of(point: [f32; 2], grid: &TokenGrid) -> Option<usize> {
    let [x0, y0, x1, y1] = grid.view;
    let [rows, cols] = grid.grid;
    let u = (f64::from(point[0]) - x0) / (x1 - x0);
    let v = (f64::from(point[1]) - y0) / (y1 - y0);
    if !(0.0..=1.0).contains(&u) || !(0.0..=1.0).contains(&v) || rows == 0 || cols == 0 {
        return None;
    }
    let col = ((u * cols as f64) as usize).min(cols - 1);
    let row = ((v * rows as f64) as usize).min(rows - 1);
    Some(row * cols + col)
}

/// The mean over patches of one frame's tokens (`[patches * dim]`, row-major): `[dim]`.
pub fn mean_token(tokens: &[f32], dim: usize) -> Vec<f32> {
    let patches = tokens.len() / dim.max(1);
    let mut mean = vec![0.0f32; dim];
    for token in tokens.chunks_exact(dim.max(1)) {
        mean.iter_mut().zip(token).for_each(|(m, t)| *m += t / patches as f32);
    }
    mean
}

/// What the set decoder reconstructs for a salient member.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SupervisionTarget {
    /// The token of the member's patch (the paper's method).
    #[default]
    Patch,
    /// The member's normalized point `[x, y]`.
    Point,
    /// The whole frame: the mean of its patch tokens.
    Image,
}

impl SupervisionTarget {
    /// Every target, in the paper's table order.
    pub const ALL: [Self; 3] = [Self::Patch, Self::Point, Self::Image];

    /// The target's name, as in configs (`patch`, `point`, `image`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Patch => "patch",
            Self::Point => "point",
            Self::Image => "image",
        }
    }

    /// Width of the target for tokens of width `dim`.
    pub fn width(self, dim: usize) -> usize {
        match self {
            Self::Patch | Self::Image => dim,
            Self::Point => 2,
        }
    }

    /// The target of a member at `patch` / `point` of a frame whose tokens are `tokens`
    /// (`[patches * dim]`, row-major).
    pub fn target(self, tokens: &[f32], dim: usize, patch: usize, point: [f32; 2]) -> Result<Vec<f32>> {
        let patches = tokens.len() / dim.max(1);
        match self {
            Self::Patch => {
                if patch >= patches {
                    return Err(Error::Internal(format!("patch {patch} outside a grid of {patches}")));
                }
                Ok(tokens[patch * dim..(patch + 1) * dim].to_vec())
            }
            Self::Point => Ok(point.to_vec()),
            Self::Image => Ok(mean_token(tokens, dim)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Brute force: the patch whose pixel rectangle contains the pixel under the point.
    fn by_pixels(point: [f32; 2], grid: &TokenGrid, size: usize) -> Option<usize> {
        let [rows, cols] = grid.grid;
        let (px, py) = ((point[0] as f64 * size as f64).floor() as i64, (point[1] as f64 * size as f64).floor() as i64);
        let (px, py) = (px.min(size as i64 - 1), py.min(size as i64 - 1));
        let [x0, y0, x1, y1] = grid.view.map(|v| (v * size as f64).round() as i64);
        if px < x0 || py < y0 || px >= x1 || py >= y1 {
            return None;
        }
        let (pw, ph) = ((x1 - x0) / cols as i64, (y1 - y0) / rows as i64);
        Some(((py - y0) / ph) as usize * cols + ((px - x0) / pw) as usize)
    }

    #[test]
    fn lookup_matches_the_pixel_rectangles() {
        // 224 px frames: a full 8x8 grid and a center crop of 192 px into a 6x6 grid.
        for grid in [TokenGrid::full([8, 8]), TokenGrid { grid: [6, 6], view: [16.0 / 224.0, 16.0 / 224.0, 208.0 / 224.0, 208.0 / 224.0] }] {
            for i in 0..224 {
                for j in (0..224).step_by(7) {
                    // Pixel centres, so that no point sits on a border.
                    let point = [(i as f32 + 0.5) / 224.0, (j as f32 + 0.5) / 224.0];
                    assert_eq!(patch_of(point, &grid), by_pixels(point, &grid, 224), "{point:?} {grid:?}");
                }
            }
        }
        let full = TokenGrid::full([2, 3]);
        assert_eq!(patch_of([1.0, 1.0], &full), Some(5));
        assert_eq!(patch_of([0.0, 0.0], &full), Some(0));
        assert_eq!(patch_of([f32::NAN, 0.5], &full), None);
        assert_eq!(patch_of([1.01, 0.5], &full), None);
    }

    #[test]
    fn targets() {
        let tokens = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        assert_eq!(SupervisionTarget::Patch.target(&tokens, 2, 1, [0.1, 0.2]).unwrap(), vec![3.0, 4.0]);
        assert_eq!(SupervisionTarget::Point.target(&tokens, 2, 1, [0.1, 0.2]).unwrap(), vec![0.1, 0.2]);
        assert_eq!(SupervisionTarget::Image.target(&tokens, 2, 1, [0.1, 0.2]).unwrap(), vec![3.0, 4.0]);
        assert!(SupervisionTarget::Patch.target(&tokens, 2, 3, [0.0; 2]).is_err());
    }
}
