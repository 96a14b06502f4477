//! Embedding flowloop in a robot stack: the stack owns the camera loop and pushes each image
//! into [`Slam::process`] as it arrives.
//!
//! The "camera" here is a driver-like callback that decodes the next PNG of a folder (KITTI 00's
//! left camera by default); a real driver would hand over the buffer of its own frame grabber or
//! video decoder the same way. Nothing of flowloop's readers is used: only [`Frame::new`] with the
//! image, a time stamp and the intrinsics. Each output carries the current pose, whether the frame
//! became a keyframe and the loops accepted at it; `finish` returns the corrected trajectory and
//! the keyframe graph.
//!
//! `cargo run --release --example embed_custom_source [-- IMAGE_DIR FX CX CY]`

use anyhow::{Context, Result};
use flowloop::image::{self, GrayImage};
use flowloop::prelude::*;
use std::path::{Path, PathBuf};

/// A stand-in for a camera driver: yields `(time stamp, image)` until the folder is exhausted.
fn camera(dir: &Path) -> Result<impl Iterator<Item = Result<(f64, GrayImage)>>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("listing {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "png"))
        .collect();
    files.sort();
    // 10 Hz, as KITTI's camera.
    Ok(files.into_iter().enumerate().map(|(i, path)| {
        let img = image::open(&path).with_context(|| format!("decoding {}", path.display()))?;
        Ok((i as f64 * 0.1, img.to_luma8()))
    }))
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (dir, fx, cx, cy) = match args.as_slice() {
        [] => (
            PathBuf::from("../shared/data/kitti/00-first100/image_0"),
            718.856,
            607.1928,
            185.2157,
        ),
        [d, fx, cx, cy] => (PathBuf::from(d), fx.parse()?, cx.parse()?, cy.parse()?),
        _ => anyhow::bail!("usage: embed_custom_source [IMAGE_DIR FX CX CY]"),
    };

    let mut slam = SlamBuilder::new(SlamConfig::default()).build()?;
    let mut intrinsics = None;
    for (index, grabbed) in camera(&dir)?.enumerate() {
        let (timestamp, img) = grabbed?;
        // The intrinsics of the camera at the size it delivers (fx = fy).
        let k = match intrinsics {
            Some(k) => k,
            None => *intrinsics.insert(PinholeIntrinsics::new(
                fx,
                fx,
                cx,
                cy,
                img.width(),
                img.height(),
            )?),
        };
        let out = slam.process(&Frame::new(index, timestamp, img, k)?)?;
        for l in &out.loop_closures {
            println!("frame {index}: loop closure to frame {}", l.matched);
        }
        if index % 20 == 0 {
            let p = out.world_from_cam.translation;
            println!(
                "frame {index:4}: world_from_cam t = [{:7.3} {:7.3} {:7.3}]{}",
                p.x,
                p.y,
                p.z,
                if out.is_keyframe { " (keyframe)" } else { "" }
            );
        }
    }
    let result = slam.finish();
    println!(
        "{} frames, {} keyframes, {} loop closures",
        result.trajectory.len(),
        result.keyframes.len(),
        result.loop_closures.len()
    );
    Ok(())
}
