//! Writes a synthetic sequence in the TartanAir layout.
//!
//! ```text
//! DIR/image_left/NNNNNN_left.png            RGB8
//! DIR/depth_left/NNNNNN_left_depth.npy      f32 (H, W), metres along the optical axis, +inf = sky
//! DIR/flow/NNNNNN_MMMMMM_flow.flo           Middlebury flow from frame N to M = N + 1
//! DIR/flow/NNNNNN_MMMMMM_mask.png           8-bit: 255 valid, 128 occluded, 0 out of view
//! DIR/pose_left.txt                         tx ty tz qx qy qz qw per frame, NED (TartanAir)
//! DIR/calib.txt                             fx fy cx cy
//! DIR/synth.json                            the SynthConfig
//! ```
//!
//! [`flowloop_io::input::TartanAirSequence::open`] reads it back (images, poses and `calib.txt`).

use super::render::FlowGroundTruth;
use super::sequence::{SynthFrame, SynthSequence};
use super::{SynthConfig, SynthError};
use flowloop_io::formats::{write_flo, write_npy_f32, write_tartanair_poses};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// What [`write_tartanair`] wrote, with statistics of the ground truth.
#[derive(Clone, Debug, PartialEq)]
pub struct WriteSummary {
    /// The output directory.
    pub dir: PathBuf,
    /// Frames written.
    pub frames: usize,
    /// Length of the camera path, metres.
    pub path_length: f64,
    /// Distance between the last and the first camera centre, metres.
    pub start_end_distance: f64,
    /// Median over frame pairs of the median valid flow magnitude, pixels.
    pub median_flow: f64,
    /// Mean fraction of valid flow pixels.
    pub valid_fraction: f64,
    /// Wall-clock time, seconds.
    pub seconds: f64,
}

fn mkdir(p: &Path) -> Result<(), SynthError> {
    std::fs::create_dir_all(p).map_err(|source| SynthError::Io {
        path: p.to_path_buf(),
        source,
    })
}

fn save_png<P, C>(img: &image::ImageBuffer<P, C>, path: &Path) -> Result<(), SynthError>
where
    P: image::PixelWithColorType,
    [P::Subpixel]: image::EncodableLayout,
    C: std::ops::Deref<Target = [P::Subpixel]>,
{
    img.save_with_format(path, image::ImageFormat::Png)
        .map_err(|e| SynthError::Image {
            path: path.to_path_buf(),
            message: e.to_string(),
        })
}

fn write_frame(dir: &Path, f: &SynthFrame) -> Result<(), SynthError> {
    let i = f.index;
    save_png(
        &f.image,
        &dir.join("image_left").join(format!("{i:06}_left.png")),
    )?;
    write_npy_f32(
        &dir.join("depth_left")
            .join(format!("{i:06}_left_depth.npy")),
        &[f.depth.height, f.depth.width],
        &f.depth.data,
    )?;
    if let Some(FlowGroundTruth { flow, mask }) = &f.flow {
        let stem = format!("{i:06}_{:06}", i + 1);
        write_flo(&dir.join("flow").join(format!("{stem}_flow.flo")), flow)?;
        save_png(mask, &dir.join("flow").join(format!("{stem}_mask.png")))?;
    }
    Ok(())
}

/// Renders the sequence of `config` and writes it to `dir` in the TartanAir layout (see the
/// module docs), calling `progress(done, total)` after each frame. Rendering of frame `i + 1`
/// overlaps with encoding and writing frame `i`.
///
/// # Errors
/// An invalid configuration, or the first file that cannot be written.
pub fn write_tartanair(
    config: &SynthConfig,
    dir: &Path,
    mut progress: impl FnMut(usize, usize),
) -> Result<WriteSummary, SynthError> {
    let start = Instant::now();
    let seq = SynthSequence::new(config)?;
    for sub in ["image_left", "depth_left", "flow"] {
        mkdir(&dir.join(sub))?;
    }
    write_tartanair_poses(&dir.join("pose_left.txt"), seq.poses())?;
    let k = seq.intrinsics_ref();
    let calib = dir.join("calib.txt");
    std::fs::write(&calib, format!("{} {} {} {}\n", k.fx, k.fy, k.cx, k.cy)).map_err(|source| {
        SynthError::Io {
            path: calib.clone(),
            source,
        }
    })?;
    let json_path = dir.join("synth.json");
    let json = serde_json::to_string_pretty(config).map_err(|source| SynthError::Json {
        path: json_path.clone(),
        source,
    })?;
    std::fs::write(&json_path, json + "\n").map_err(|source| SynthError::Io {
        path: json_path.clone(),
        source,
    })?;

    let n = seq.len();
    let mut medians = Vec::with_capacity(n);
    let mut valid = 0.0;
    let mut current = seq.frame(0)?;
    for i in 0..n {
        let (written, next) = rayon::join(
            || write_frame(dir, &current),
            || (i + 1 < n).then(|| seq.frame(i + 1)),
        );
        written?;
        if let Some(f) = &current.flow {
            medians.push(f.median_magnitude().unwrap_or(0.0));
            valid += f.valid_fraction();
        }
        progress(i + 1, n);
        match next {
            Some(f) => current = f?,
            None => break,
        }
    }
    medians.sort_by(f64::total_cmp);
    let poses = seq.poses();
    let path_length = poses
        .windows(2)
        .map(|w| (w[1].translation - w[0].translation).norm())
        .sum();
    Ok(WriteSummary {
        dir: dir.to_path_buf(),
        frames: n,
        path_length,
        start_end_distance: (poses[n - 1].translation - poses[0].translation).norm(),
        median_flow: medians.get(medians.len() / 2).copied().unwrap_or(0.0),
        valid_fraction: valid / (n - 1).max(1) as f64,
        seconds: start.elapsed().as_secs_f64(),
    })
}
