//! Loop-closer benchmark: milliseconds per keyframe of the pipeline's loop closer (the shipped
//! student descriptor, ORB verification, default `LoopCloserParams`) with a large database,
//! split into its stages (describe, ORB features, retrieval, verification).
//!
//! The database holds `LOOP_CLOSER_N` keyframes (default 10,000): the keyframes of one lap of
//! the `run synth` route (every 3rd frame, 640x480, ground-truth poses), processed by the closer
//! itself, then copies of them ([`DescriptorLoopCloser::insert`]) laid down as earlier laps at
//! the same places, so that retrieval searches `N` real descriptors and every verified
//! candidate is a real keyframe of the same streets (look-alikes included). The queries are the
//! keyframes of the second lap, which revisit the first lap's places; a loop found for most of
//! them shows that the benchmark measures the real work.
//!
//! `cargo bench --bench loop_closer` (`LOOP_CLOSER_N=1000` for a smaller database).

use flowloop::geometry::Se3;
use flowloop::pipeline::{FrameIndex, KeyframeId};
use flowloop::place_recognition::{
    CloserTimings, DescriptorLoopCloser, KeyframeInfo, LoopCloser, LoopCloserParams, LoopReport,
};
use flowloop_synth::{SynthConfig, SynthSequence};
use std::time::Instant;

/// Frames between keyframes (the pipeline makes one about every 3 frames on this route).
const KEYFRAME_EVERY: usize = 3;

fn info(id: usize, frame_index: usize, timestamp: f64, world_from_cam: Se3) -> KeyframeInfo {
    KeyframeInfo {
        id: KeyframeId(id),
        frame_index: FrameIndex(frame_index),
        timestamp,
        world_from_cam,
        local_scale: 1.0,
    }
}

fn main() -> anyhow::Result<()> {
    let n: usize = std::env::var("LOOP_CLOSER_N")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(10_000);
    let config = SynthConfig::default();
    let lap = config.frames;
    let seq = SynthSequence::laps(&config, 2)?;
    let k = *seq.intrinsics_ref();
    let t0 = Instant::now();
    let mut closer = DescriptorLoopCloser::student(None, LoopCloserParams::default())?;
    // Lap 1 through the closer: its descriptors and features.
    let mut first = Vec::new();
    for i in (0..lap).step_by(KEYFRAME_EVERY) {
        let f = seq.frame(i)?.to_frame(k);
        let id = first.len();
        closer.process_keyframe(&info(id, i, f.timestamp, seq.poses()[i]), &f)?;
        first.push((i, f.timestamp, seq.poses()[i]));
    }
    let per_lap = first.len();
    // Earlier "laps": copies of lap 1, older in time and frame index; then lap 1 itself
    // (`c == copies`), at its own time, the revisits' right matches.
    let mut big = DescriptorLoopCloser::student(None, LoopCloserParams::default())?;
    let copies = n.saturating_sub(per_lap).div_ceil(per_lap.max(1));
    let period = (2 * lap) as f64 / 10.0 + 1000.0;
    for c in 0..=copies {
        for (id, &(i, ts, pose)) in first.iter().enumerate() {
            if c < copies && big.database().len() + per_lap >= n.max(per_lap) {
                break;
            }
            let d = closer.database().descriptor(id).map(<[f32]>::to_vec);
            let (Some(d), Some(features)) = (d, closer.features(KeyframeId(id)).cloned()) else {
                continue;
            };
            let t = ts - (copies - c) as f64 * period;
            let kf = info(big.database().len(), c * lap + i, t, pose);
            big.insert(&kf, &d, features)?;
        }
    }
    let offset = copies * lap;
    eprintln!(
        "database: {} keyframes ({} of lap 1, {copies} copies), built in {:.1} s",
        big.database().len(),
        per_lap,
        t0.elapsed().as_secs_f64()
    );

    // Lap 2's keyframes as queries.
    let mut total = Vec::new();
    let mut stages: Vec<CloserTimings> = Vec::new();
    let mut with_loop = 0;
    for i in (lap..2 * lap).step_by(KEYFRAME_EVERY) {
        let f = seq.frame(i)?.to_frame(k);
        let kf = info(
            big.database().len(),
            offset + i,
            f.timestamp,
            seq.poses()[i],
        );
        let t = Instant::now();
        let loops = big.process_keyframe(&kf, &f)?;
        total.push(t.elapsed().as_secs_f64() * 1e3);
        stages.push(big.last_timings());
        with_loop += usize::from(!loops.is_empty());
    }
    let col = |f: fn(&CloserTimings) -> f64| -> Vec<f64> { stages.iter().map(f).collect() };
    let retrieval_verification: Vec<f64> = col(|s| s.retrieval_ms + s.verification_ms);
    let row = |name: &str, v: &[f64]| {
        println!(
            "  {name:<26} median {:7.2} ms   max {:7.2} ms",
            LoopReport::median(v),
            LoopReport::max(v)
        );
    };
    println!(
        "loop closer, {} keyframes in the database, {} queries ({} closed a loop), {:.1} candidates verified per query:",
        big.database().len(),
        total.len(),
        with_loop,
        stages.iter().map(|s| s.verified as f64).sum::<f64>() / stages.len().max(1) as f64
    );
    row("describe (student)", &col(|s| s.describe_ms));
    row("ORB features", &col(|s| s.features_ms));
    row("retrieval", &col(|s| s.retrieval_ms));
    row("verification", &col(|s| s.verification_ms));
    row("retrieval + verification", &retrieval_verification);
    row("whole keyframe", &total);
    Ok(())
}
