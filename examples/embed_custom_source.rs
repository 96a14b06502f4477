//! Embedding flowloop in a robot stack: frames pushed one by one into [`Slam::process`].
//!
//! Here the frames come from the project's synthetic world (any camera driver works the same way:
//! build a [`Frame`] per image and call `process`). Each output carries the current pose, whether
//! the frame became a keyframe and the loops accepted at it; `finish` returns the corrected
//! trajectory and the keyframe graph.
//!
//! `cargo run --release --example embed_custom_source`

use anyhow::Result;
use flowloop::input::Frame;
use flowloop::pipeline::{SlamBuilder, SlamConfig};
use flowloop_synth::{SynthConfig, SynthSequence, TrajectoryKind};

fn main() -> Result<()> {
    let camera = SynthSequence::new(&SynthConfig {
        trajectory: TrajectoryKind::Loop,
        frames: 120,
        width: 320,
        height: 240,
        ..SynthConfig::default()
    })?;
    let mut slam = SlamBuilder::new(SlamConfig::default()).build()?;
    for frame in camera {
        // A driver would fill these fields from its own image and clock.
        let frame: Frame = frame?;
        let out = slam.process(&frame)?;
        if !out.loop_closures.is_empty() {
            println!(
                "frame {}: {} loop closure(s)",
                out.index,
                out.loop_closures.len()
            );
        }
        let p = out.world_from_cam.translation;
        if out.index % 20 == 0 {
            println!(
                "frame {:4}: world_from_cam t = [{:7.3} {:7.3} {:7.3}]",
                out.index, p.x, p.y, p.z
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
