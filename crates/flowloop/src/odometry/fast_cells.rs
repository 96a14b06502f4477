//! Cell-bucketed FAST corners: kornia's [`fast_detect_cells_u8`] result at one row scan per
//! threshold.
//!
//! kornia's cell detector runs [`fast_detect_rect_u8`] per cell, and that function scans the
//! cell's rows **over the full image width** and keeps the corners whose column falls in the
//! cell. On a 1241-pixel KITTI image with 32-pixel cells every row is scanned 39 times per
//! threshold of the cascade, and FAST took a third of a frame (`perf`, KITTI 00). Here each
//! threshold scans the row bands that still hold an unsatisfied cell once, with the same
//! row kernel ([`fast_detect_rows_u8`]), and deals the corners out to their cells. The
//! thresholds, the per-cell cascade, the top-k by response and the output order (cells in
//! row-major order, each cell's corners by descending response, ties in scan order) are
//! kornia's, and a test checks the result against kornia's on real and synthetic images.
//!
//! [`fast_detect_cells_u8`]: kornia_imgproc::features::fast_detect_cells_u8
//! [`fast_detect_rect_u8`]: kornia_imgproc::features::fast_detect_rect_u8

use kornia_image::Image;
use kornia_imgproc::features::{CellDetectConfig, CellKeypoint, fast_detect_rows_u8};

/// FAST corners of `image`, at most `cfg.target_per_cell` per cell of the `cfg.cell_size`
/// grid, skipping the cells flagged in `occupied` (row-major, one flag per cell; a slice of
/// another length is ignored, i.e. every cell is searched). Each cell takes the first
/// threshold of `cfg.threshold_cascade` that gives it `target_per_cell` corners (or the
/// last threshold's corners), and keeps the strongest.
pub(crate) fn fast_cells(
    image: &Image<u8, 1>,
    cfg: &CellDetectConfig,
    occupied: Option<&[bool]>,
) -> Vec<CellKeypoint> {
    let (w, h) = (image.width(), image.height());
    let cell = cfg.cell_size;
    if cell == 0 || w == 0 || h == 0 || cfg.threshold_cascade.is_empty() {
        return Vec::new();
    }
    let (nx, ny) = (w.div_ceil(cell), h.div_ceil(cell));
    let margin = cfg.border.max(3);
    let mut pending: Vec<bool> = match occupied {
        Some(o) if o.len() == nx * ny => o.iter().map(|&b| !b).collect(),
        _ => vec![true; nx * ny],
    };
    let mut found: Vec<Vec<([f32; 2], f32)>> = vec![Vec::new(); nx * ny];
    let last = cfg.threshold_cascade.len() - 1;
    for (ti, &threshold) in cfg.threshold_cascade.iter().enumerate() {
        let t_norm = (threshold / 255.0).clamp(0.0, 1.0);
        let band_pending =
            |pending: &[bool], cy: usize| pending[cy * nx..(cy + 1) * nx].iter().any(|&p| p);
        let mut cy = 0;
        while cy < ny {
            if !band_pending(&pending, cy) {
                cy += 1;
                continue;
            }
            // A run of consecutive bands with pending cells: one scan.
            let start = cy;
            while cy < ny && band_pending(&pending, cy) {
                cy += 1;
            }
            let rows = (start * cell).max(margin)..(cy * cell).min(h.saturating_sub(margin));
            for id in start * nx..cy * nx {
                if pending[id] {
                    found[id].clear();
                }
            }
            if !rows.is_empty() {
                // One band of cells per task on all cores, the corners in scan order.
                use rayon::prelude::*;
                let bands: Vec<std::ops::Range<usize>> = (start..cy)
                    .map(|b| (b * cell).max(rows.start)..((b + 1) * cell).min(rows.end))
                    .filter(|r| !r.is_empty())
                    .collect();
                let corners: Vec<Vec<([usize; 2], f32)>> = bands
                    .into_par_iter()
                    .map(|r| fast_detect_rows_u8(image, t_norm, cfg.arc_length, cfg.border, r))
                    .collect();
                for ([y, x], r) in corners.into_iter().flatten() {
                    let id = (y / cell) * nx + x / cell;
                    // kornia's column bounds of a cell: [max(x0, margin), min(x1, w - margin)).
                    if x >= margin && x < w.saturating_sub(margin) && pending[id] {
                        found[id].push(([x as f32, y as f32], r));
                    }
                }
            }
            for id in start * nx..cy * nx {
                if pending[id] && (found[id].len() >= cfg.target_per_cell || ti == last) {
                    pending[id] = false;
                    let c = &mut found[id];
                    // Scan order (row-major), then a stable sort by response, as kornia.
                    c.sort_by(|a, b| {
                        (a.0[1], a.0[0])
                            .partial_cmp(&(b.0[1], b.0[0]))
                            .unwrap_or(std::cmp::Ordering::Equal)
                    });
                    if c.len() > cfg.target_per_cell {
                        c.sort_by(|a, b| {
                            b.1.partial_cmp(&a.1).unwrap_or(std::cmp::Ordering::Equal)
                        });
                        c.truncate(cfg.target_per_cell);
                    }
                }
            }
        }
    }
    found
        .into_iter()
        .enumerate()
        .flat_map(|(id, c)| {
            c.into_iter().map(move |(xy, response)| CellKeypoint {
                xy,
                response,
                cell_id: id as u32,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use kornia_image::ImageSize;
    use kornia_imgproc::features::fast_detect_cells_u8;

    fn config(cell: usize, target: usize) -> CellDetectConfig {
        CellDetectConfig {
            cell_size: cell,
            threshold_cascade: vec![20.0, 10.0, 5.0],
            target_per_cell: target,
            arc_length: 9,
            border: 12,
        }
    }

    fn same(a: &[CellKeypoint], b: &[CellKeypoint]) -> bool {
        a.len() == b.len()
            && a.iter()
                .zip(b)
                .all(|(p, q)| p.xy == q.xy && p.response == q.response && p.cell_id == q.cell_id)
    }

    /// A textured image with flat regions (cells that fall through the whole cascade) and a
    /// width that is not a multiple of the cell size.
    fn synthetic(w: usize, h: usize) -> Image<u8, 1> {
        let v: Vec<u8> = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f32, (i / w) as f32);
                if x > 0.7 * w as f32 {
                    return 128; // flat: no corner at any threshold
                }
                let t =
                    0.5 + 0.25 * (0.21 * x).sin() * (0.17 * y).cos() + 0.2 * (0.05 * x * y).sin();
                (t.clamp(0.0, 1.0) * 255.0) as u8
            })
            .collect();
        Image::new(
            ImageSize {
                width: w,
                height: h,
            },
            v,
        )
        .unwrap()
    }

    #[test]
    fn matches_kornia_cell_detector_on_synthetic_images() {
        for (w, h, cell, target) in [(333, 201, 32, 2), (160, 120, 16, 1), (97, 64, 40, 5)] {
            let img = synthetic(w, h);
            let cfg = config(cell, target);
            let (nx, ny) = (w.div_ceil(cell), h.div_ceil(cell));
            let occupied: Vec<bool> = (0..nx * ny).map(|i| i % 3 == 1).collect();
            for occ in [None, Some(occupied.as_slice())] {
                let ours = fast_cells(&img, &cfg, occ);
                let theirs = fast_detect_cells_u8(&img, &cfg, occ);
                assert!(!theirs.is_empty(), "{w}x{h}: the fixture has corners");
                assert!(
                    same(&ours, &theirs),
                    "{w}x{h} cell {cell}: {} vs {} corners",
                    ours.len(),
                    theirs.len()
                );
            }
        }
    }

    #[test]
    fn matches_kornia_cell_detector_on_kitti() {
        let root = std::env::var_os("FLOWLOOP_SHARED_DATA").map_or_else(
            || std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"),
            std::path::PathBuf::from,
        );
        let path = root.join("kitti/00-first100/image_0/000000.png");
        let Ok(img) = image::open(&path) else {
            panic!("fixture {} missing", path.display());
        };
        let g = img.to_luma8();
        let (w, h) = (g.width() as usize, g.height() as usize);
        let img = Image::new(
            ImageSize {
                width: w,
                height: h,
            },
            g.into_raw(),
        )
        .unwrap();
        let cfg = config(32, 2);
        let ours = fast_cells(&img, &cfg, None);
        let theirs = fast_detect_cells_u8(&img, &cfg, None);
        assert!(theirs.len() > 500, "{} corners", theirs.len());
        assert!(
            same(&ours, &theirs),
            "{} vs {} corners",
            ours.len(),
            theirs.len()
        );
    }
}
