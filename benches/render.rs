//! Render speed of the synthetic world, frames per second, on a 2-thread rayon pool (the CI
//! machine has 2 cores).
//!
//! `cargo bench --bench render` reports, for 640x480 and 320x240:
//! - `render` — image + depth (the goal is at least 10 frames/s at 640x480);
//! - `depth_only` — the ray casting alone (the baseline that shows the shading cost);
//! - `flow_mask` — forward flow and occlusion mask to the next frame (one visibility ray per
//!   pixel);
//! - `render_1_thread` — `render` on a 1-thread pool, for the parallel speed-up.
//!
//! Criterion prints throughput in elements/s: one element is one frame.

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use flowloop_synth::{
    Condition, SynthConfig, TrajectoryKind, World, flow_between, render, render_depth,
    trajectory_poses,
};
use std::hint::black_box;

fn bench_render(c: &mut Criterion) {
    let world = World::new(0);
    let frames = 64;
    let poses = trajectory_poses(TrajectoryKind::Loop, world.layout(), frames, 0)
        .unwrap_or_else(|e| panic!("trajectory: {e}"));
    let pool2 = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap_or_else(|e| panic!("rayon pool: {e}"));
    let pool1 = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap_or_else(|e| panic!("rayon pool: {e}"));
    for (w, h) in [(640u32, 480u32), (320, 240)] {
        let cfg = SynthConfig {
            width: w,
            height: h,
            ..SynthConfig::default()
        };
        let k = cfg.intrinsics();
        let mut g = c.benchmark_group(format!("synth_{w}x{h}"));
        g.throughput(Throughput::Elements(1));
        g.sample_size(20);
        let mut i = 0usize;
        g.bench_function("render", |b| {
            b.iter(|| {
                i = (i + 1) % frames;
                pool2.install(|| black_box(render(&world, &poses[i], &k, Condition::Day)))
            })
        });
        g.bench_function("render_night", |b| {
            b.iter(|| {
                i = (i + 1) % frames;
                pool2.install(|| black_box(render(&world, &poses[i], &k, Condition::Night)))
            })
        });
        g.bench_function("depth_only", |b| {
            b.iter(|| {
                i = (i + 1) % frames;
                pool2.install(|| black_box(render_depth(&world, &poses[i], &k)))
            })
        });
        let depths: Vec<_> = pool2.install(|| {
            (0..frames - 1)
                .map(|j| render_depth(&world, &poses[j], &k))
                .collect()
        });
        g.bench_function("flow_mask", |b| {
            b.iter(|| {
                i = (i + 1) % (frames - 1);
                pool2.install(|| {
                    black_box(flow_between(
                        &world,
                        &k,
                        &poses[i],
                        &depths[i],
                        &poses[i + 1],
                    ))
                })
            })
        });
        g.bench_function("render_1_thread", |b| {
            b.iter(|| {
                i = (i + 1) % frames;
                pool1.install(|| black_box(render(&world, &poses[i], &k, Condition::Day)))
            })
        });
        g.finish();
    }
}

criterion_group!(benches, bench_render);
criterion_main!(benches);
