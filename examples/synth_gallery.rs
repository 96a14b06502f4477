//! Renders the same view of the synthetic city under every condition and prints render times.
//!
//! ```text
//! cargo run --profile bench --no-default-features --example synth_gallery -- /tmp/gallery [W H [FRAME]]
//! ```
//!
//! Writes `DIR/<condition>.png` (frame FRAME, default 40, of the default 300-frame `loop`) and
//! `DIR/depth.png` (inverse depth) and `DIR/mask.png` (flow mask), and prints the wall and CPU
//! time of each render and of the flow (CPU time is the honest cost on a shared machine).

use flowloop_synth::{
    Condition, SynthConfig, TrajectoryKind, World, flow_between, render, trajectory_poses,
};
use std::time::Instant;

type Result<T> = std::result::Result<T, Box<dyn std::error::Error>>;

/// Process CPU time (user + system) in seconds, from `/proc/self/stat` on Linux; `None`
/// elsewhere. Unlike wall time it is not inflated when other processes share the cores.
fn cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let rest = stat.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

/// Runs `f` `n` times; returns (wall ms, CPU ms) per run.
fn time<T>(n: usize, mut f: impl FnMut() -> T) -> (f64, Option<f64>, T) {
    let (t, c) = (Instant::now(), cpu_seconds());
    let mut out = f();
    for _ in 1..n {
        out = f();
    }
    let wall = 1e3 * t.elapsed().as_secs_f64() / n as f64;
    let cpu = c.zip(cpu_seconds()).map(|(a, b)| 1e3 * (b - a) / n as f64);
    (wall, cpu, out)
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let dir = std::path::PathBuf::from(args.first().map_or("/tmp/synth_gallery", String::as_str));
    let num =
        |i: usize, d: u32| -> Result<u32> { args.get(i).map_or(Ok(d), |s| Ok(s.parse::<u32>()?)) };
    let (w, h, frame) = (num(1, 640)?, num(2, 480)?, num(3, 40)? as usize);
    std::fs::create_dir_all(&dir)?;
    let cfg = SynthConfig {
        width: w,
        height: h,
        ..SynthConfig::default()
    };
    let world = World::new(cfg.seed);
    let poses = trajectory_poses(TrajectoryKind::Loop, world.layout(), cfg.frames, cfg.seed)?;
    let k = cfg.intrinsics();
    let pose = poses[frame.min(poses.len() - 2)];
    let mut depth = None;
    let reps = 5;
    println!(
        "per frame, {w}x{h}, {} rayon threads (CPU ms: all threads together):",
        rayon::current_num_threads()
    );
    for c in Condition::ALL {
        let (wall, cpu, view) = time(reps, || render(&world, &pose, &k, c));
        println!(
            "{c:>6}: {wall:.1} ms wall, {:.1} ms CPU",
            cpu.unwrap_or(f64::NAN)
        );
        let path = dir.join(format!("{c}.png"));
        view.image.save(&path)?;
        println!("        {}", path.display());
        depth = Some(view.depth);
    }
    if let Some(d) = depth {
        let next = poses[frame.min(poses.len() - 2) + 1];
        let (wall, cpu, gt) = time(reps, || flow_between(&world, &k, &pose, &d, &next));
        println!(
            "  flow: {wall:.1} ms wall, {:.1} ms CPU, median {:.2} px, {:.1} % valid",
            cpu.unwrap_or(f64::NAN),
            gt.median_magnitude().unwrap_or(0.0),
            100.0 * gt.valid_fraction()
        );
        let inv: Vec<u8> = d
            .data
            .iter()
            .map(|z| (255.0 * (2.0 / z).min(1.0)) as u8)
            .collect();
        let img = image::GrayImage::from_raw(w, h, inv).ok_or("depth image size")?;
        img.save(dir.join("depth.png"))?;
        gt.mask.save(dir.join("mask.png"))?;
    }
    Ok(())
}
