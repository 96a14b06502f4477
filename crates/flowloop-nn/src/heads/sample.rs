//! Flow-only samples (two frames and their exact flow) and the reader of ground-truth flow pairs
//! in FlyingChairs' layout. The generators of synthetic pairs live in `flowloop-train`.

use crate::flow::FlowError;
use flowloop_io::formats::FlowField;

/// A flow-only training pair (no camera motion).
#[derive(Clone, Debug)]
pub struct FlowSample {
    /// Frame 0.
    pub img0: image::RgbImage,
    /// Frame 1 (same size).
    pub img1: image::RgbImage,
    /// Exact flow from frame 0 to frame 1.
    pub flow: FlowField,
}

/// Reads the ground-truth flow pairs of `dir` in FlyingChairs' layout: `NAME-img0.EXT`,
/// `NAME-img1.EXT` (any image format) and `NAME-gt.flo` (Middlebury), sorted by `NAME`.
///
/// # Errors
/// [`FlowError::Input`] naming the file that is missing, unreadable, or whose size disagrees
/// with its pair's, or the directory if it holds no pair.
pub fn read_flow_pairs(dir: &std::path::Path) -> Result<Vec<(String, FlowSample)>, FlowError> {
    let err = |e: &dyn std::fmt::Display| FlowError::Input(format!("flow pairs: {e}"));
    let mut out = Vec::new();
    for img0 in flowloop_io::input::list_images(dir).map_err(|e| err(&e))? {
        let Some(name) = img0
            .file_stem()
            .and_then(|s| s.to_str())
            .and_then(|s| s.strip_suffix("-img0"))
        else {
            continue;
        };
        let ext = img0.extension().and_then(|e| e.to_str()).unwrap_or("");
        let img1 = dir.join(format!("{name}-img1.{ext}"));
        let gt = dir.join(format!("{name}-gt.flo"));
        let a = flowloop_io::input::FrameImage::open(&img0).map_err(|e| err(&e))?;
        let b = flowloop_io::input::FrameImage::open(&img1).map_err(|e| err(&e))?;
        let flow = flowloop_io::formats::read_flo(&gt).map_err(|e| err(&e))?;
        let size = (a.width() as usize, a.height() as usize);
        for (p, s) in [
            (&img1, (b.width() as usize, b.height() as usize)),
            (&gt, (flow.width, flow.height)),
        ] {
            if s != size {
                return Err(err(&format!(
                    "{} is {}x{}, but {} is {}x{}",
                    p.display(),
                    s.0,
                    s.1,
                    img0.display(),
                    size.0,
                    size.1
                )));
            }
        }
        out.push((
            name.to_owned(),
            FlowSample {
                img0: a.to_rgb(),
                img1: b.to_rgb(),
                flow,
            },
        ));
    }
    if out.is_empty() {
        return Err(err(&format!("{}: no NAME-img0 image", dir.display())));
    }
    Ok(out)
}
