//! Learned front end throughput: pairs/s of the `tiny` and `paper` presets at 320x320 and
//! 192x640 (KITTI-like), and the GFLOP/s they reach against candle's own f32 matmul peak
//! measured in the same process.
//!
//! Run with `cargo bench --bench flow` (set `RAYON_NUM_THREADS` to pin the thread count). The
//! networks use random weights (speed does not depend on the values) held as constants, as in
//! inference. After criterion's report a summary table is printed:
//! `preset size mode ms/pair pairs/s GFLOP/pair GFLOP/s %peak`. "pair" runs both encoders;
//! "stream" reuses the previous frame's encoding (one encoder pass per pair, as in a video).
//! A stage breakdown follows (encoder, correlation + latent cost encoder, one decoder
//! iteration, triple head), then the `tiny` throughput of `Estimator::estimate_sequence` with one
//! worker and with one pair in flight per core (run with `CANDLE_NUM_THREADS=1` so candle's own
//! element-wise pool does not serialise the workers). `FLOWLOOP_BENCH_PRESET=tiny` limits these to one preset, and a criterion filter that
//! matches nothing (e.g. `-- none`) skips the criterion part.

#![allow(clippy::expect_used, clippy::unwrap_used)]

use candle_core::{DType, Device, Tensor};
use criterion::{Criterion, criterion_group, criterion_main};
use flowloop::heads::{DualTaskNet, ModelConfig};
use std::cell::RefCell;
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

thread_local! {
    static TIMES: RefCell<BTreeMap<String, Vec<f64>>> = const { RefCell::new(BTreeMap::new()) };
}

fn record(name: &str, per_iter: f64) {
    TIMES.with(|t| {
        t.borrow_mut()
            .entry(name.to_string())
            .or_default()
            .push(per_iter)
    });
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s[s.len() / 2]
}

fn constant_net(cfg: &ModelConfig, dev: &Device) -> DualTaskNet {
    let (_, store) = DualTaskNet::init(cfg, 0, dev).expect("init");
    let consts = store
        .tensors()
        .into_iter()
        .map(|(k, v)| (k, v.detach()))
        .collect();
    let vb = candle_nn::VarBuilder::from_tensors(consts, DType::F32, dev);
    DualTaskNet::new(vb, cfg).expect("build")
}

type Setup = (usize, DualTaskNet, Tensor, Tensor, Tensor);

/// A 90-degree camera for `h x w` frames.
fn camera(h: usize, w: usize) -> flowloop::geometry::PinholeIntrinsics {
    let (fw, fh) = (w as f64, h as f64);
    flowloop::geometry::PinholeIntrinsics::new(
        fw / 2.0,
        fw / 2.0,
        fw / 2.0,
        fh / 2.0,
        w as u32,
        h as u32,
    )
    .expect("camera")
}

/// A constant-weight network of `preset` and two random `h x w` frames with their intrinsics.
fn setup(preset: &str, h: usize, w: usize) -> Setup {
    let dev = Device::Cpu;
    let cfg = ModelConfig::preset(preset).expect("preset");
    let net = constant_net(&cfg, &dev);
    let img0 = Tensor::randn(0f32, 0.5, (1, 3, h, w), &dev).expect("randn");
    let img1 = Tensor::randn(0f32, 0.5, (1, 3, h, w), &dev).expect("randn");
    let intr = net
        .intrinsics_input(&[camera(h, w)], h, w, &dev)
        .expect("intrinsics");
    (cfg.flow.decoder.iters, net, img0, img1, intr)
}

/// Times the slow `paper` cases with a plain loop (one warm-up, median of `reps`).
fn time_paper(reps: usize) {
    for (preset, h, w) in CASES {
        if preset != "paper" {
            continue;
        }
        let (iters, net, img0, img1, intr) = setup(preset, h, w);
        let pair = time_it(reps, || {
            let _ = net
                .forward(&img0, &img1, &intr, iters, false)
                .expect("forward");
        });
        record(&format!("{preset}_{w}x{h} pair"), pair);
        let e0 = net.flow_net().encode(&img0).expect("encode");
        let stream = time_it(reps, || {
            let e1 = net.flow_net().encode(&img1).expect("encode");
            let _ = net
                .forward_encoded(&e0, &e1, &intr, iters, false)
                .expect("forward");
        });
        record(&format!("{preset}_{w}x{h} stream"), stream);
    }
}

const CASES: [(&str, usize, usize); 4] = [
    ("tiny", 320, 320),
    ("tiny", 192, 640),
    ("paper", 320, 320),
    ("paper", 192, 640),
];

fn bench(c: &mut Criterion) {
    let dev = Device::Cpu;
    // candle's matmul peak: 2048^3 f32 product.
    let n = 2048;
    let a = Tensor::randn(0f32, 1.0, (n, n), &dev).expect("randn");
    let b = Tensor::randn(0f32, 1.0, (n, n), &dev).expect("randn");
    let mut g = c.benchmark_group("matmul");
    g.sample_size(10).measurement_time(Duration::from_secs(5));
    g.bench_function("f32_2048", |bb| {
        bb.iter_custom(|iters| {
            let t = Instant::now();
            for _ in 0..iters {
                let _ = a.matmul(&b).expect("matmul");
            }
            let d = t.elapsed();
            record("matmul", d.as_secs_f64() / iters as f64);
            d
        })
    });
    g.finish();

    let mut g = c.benchmark_group("pairs");
    g.sample_size(10).measurement_time(Duration::from_secs(10));
    for (preset, h, w) in CASES {
        let name = format!("{preset}_{w}x{h}");
        if preset == "paper" {
            // Seconds per pair: timed below with a plain loop (criterion's minimum of ten
            // samples would take minutes).
            continue;
        }
        // Set-up inside the closures: criterion only calls those its filter selects.
        let make = move || setup(preset, h, w);
        let key = format!("{name} pair");
        g.bench_function(format!("{name}_pair"), |bb| {
            let (iters, net, img0, img1, intr) = make();
            bb.iter_custom(|n| {
                let t = Instant::now();
                for _ in 0..n {
                    let _ = net
                        .forward(&img0, &img1, &intr, iters, false)
                        .expect("forward");
                }
                let d = t.elapsed();
                record(&key, d.as_secs_f64() / n as f64);
                d
            })
        });
        let key = format!("{name} stream");
        g.bench_function(format!("{name}_stream"), |bb| {
            let (iters, net, img0, img1, intr) = make();
            let e0 = net.flow_net().encode(&img0).expect("encode");
            bb.iter_custom(|n| {
                let t = Instant::now();
                for _ in 0..n {
                    let e1 = net.flow_net().encode(&img1).expect("encode");
                    let _ = net
                        .forward_encoded(&e0, &e1, &intr, iters, false)
                        .expect("forward");
                }
                let d = t.elapsed();
                record(&key, d.as_secs_f64() / n as f64);
                d
            })
        });
    }
    g.finish();
    if std::env::var("FLOWLOOP_BENCH_PRESET").map_or(true, |p| p == "paper") {
        time_paper(2);
    }

    let peak = TIMES.with(|t| {
        t.borrow()
            .get("matmul")
            .map(|v| 2.0 * (n as f64).powi(3) / median(v) / 1e9)
    });
    let threads = candle_core::utils::get_num_threads();
    println!(
        "\nflowloop learned front end, {threads} threads; candle f32 matmul peak (2048^3): {:.1} GFLOP/s",
        peak.unwrap_or(f64::NAN)
    );
    println!(
        "{:<6} {:>8} {:<6} {:>9} {:>8} {:>10} {:>8} {:>6}",
        "preset", "WxH", "mode", "ms/pair", "pairs/s", "GFLOP/pair", "GFLOP/s", "%peak"
    );
    for (preset, h, w) in CASES {
        let cfg = ModelConfig::preset(preset).expect("preset");
        let iters = cfg.flow.decoder.iters;
        let full = cfg.forward_flops(1, h, w, iters);
        for mode in ["pair", "stream"] {
            let key = format!("{preset}_{w}x{h} {mode}");
            let Some(s) = TIMES.with(|t| t.borrow().get(&key).map(|v| median(v))) else {
                continue;
            };
            let flops = if mode == "pair" {
                full
            } else {
                full - flowloop::heads::encoder_forward_flops(&cfg.flow, 1, h, w)
            };
            let gf = flops / s / 1e9;
            println!(
                "{:<6} {:>8} {:<6} {:>9.1} {:>8.2} {:>10.2} {:>8.1} {:>5.1}%",
                preset,
                format!("{w}x{h}"),
                mode,
                s * 1e3,
                1.0 / s,
                flops / 1e9,
                gf,
                100.0 * gf / peak.unwrap_or(f64::NAN)
            );
        }
    }
}

/// Median seconds of `reps` runs of `f` (after one warm-up run).
fn time_it(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    let mut v: Vec<f64> = (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .collect();
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Where the time of one streamed pair goes, from the public API: one encoder pass, the flow
/// with one decoder iteration (correlation + latent cost encoder + one iteration), each further
/// iteration, and the triple head.
fn stage_breakdown() {
    println!(
        "\nstage breakdown (median ms): {:<6} {:>8} {:>8} {:>10} {:>9} {:>6} {:>7}",
        "preset", "WxH", "encode", "corr+cost", "per-iter", "iters", "heads"
    );
    let only = std::env::var("FLOWLOOP_BENCH_PRESET").ok();
    for (preset, h, w) in CASES {
        if only.as_deref().is_some_and(|o| o != preset) {
            continue;
        }
        let cfg = ModelConfig::preset(preset).expect("preset");
        let reps = if preset == "tiny" { 7 } else { 2 };
        let (iters, net, img0, img1, intr) = setup(preset, h, w);
        let fnet = net.flow_net();
        let e0 = fnet.encode(&img0).expect("encode");
        let e1 = fnet.encode(&img1).expect("encode");
        let enc = time_it(reps, || {
            let _ = fnet.encode(&img1).expect("encode");
        });
        let one = time_it(reps, || {
            let _ = fnet.flow_from_encoded(&e0, &e1, 1, false).expect("flow");
        });
        let all = time_it(reps, || {
            let _ = fnet
                .flow_from_encoded(&e0, &e1, iters, false)
                .expect("flow");
        });
        let full = time_it(reps, || {
            let _ = net
                .forward_encoded(&e0, &e1, &intr, iters, false)
                .expect("forward");
        });
        let per_iter = (all - one) / (iters.max(2) - 1) as f64;
        println!(
            "                             {:<6} {:>8} {:>8.1} {:>10.1} {:>9.1} {:>6} {:>7.1}",
            preset,
            format!("{w}x{h}"),
            enc * 1e3,
            (one - per_iter) * 1e3,
            per_iter * 1e3,
            iters,
            (full - all) * 1e3
        );
        // The same split of the analytic FLOP count.
        let enc_f = flowloop::heads::encoder_forward_flops(&cfg.flow, 1, h, w);
        let f1 = flowloop::heads::flow_forward_flops(&cfg.flow, 1, h, w, 1);
        let fi = flowloop::heads::flow_forward_flops(&cfg.flow, 1, h, w, iters.max(2));
        let it_f = (fi - f1) / (iters.max(2) - 1) as f64;
        println!(
            "                       GFLOP {:<6} {:>8} {:>8.3} {:>10.3} {:>9.3} {:>6} {:>7.3}",
            preset,
            format!("{w}x{h}"),
            enc_f / 1e9,
            (f1 - it_f - 2.0 * enc_f) / 1e9,
            it_f / 1e9,
            iters,
            flowloop::heads::head_forward_flops(&cfg, 1, h, w) / 1e9
        );
    }
}

/// Streamed throughput of the library's `Estimator::estimate_sequence` (each frame encoded
/// once, consecutive pairs) with one worker and with one pair in flight per core, in the same
/// run. Run with `CANDLE_NUM_THREADS=1` so that the workers do not queue on candle's shared
/// element-wise pool.
fn sequence_throughput() {
    let only = std::env::var("FLOWLOOP_BENCH_PRESET").ok();
    if only.as_deref().is_some_and(|o| o != "tiny") {
        return;
    }
    let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
    println!(
        "\nEstimator::estimate_sequence (tiny, pairs/s over 41 frames): size, 1 worker, {cores} workers, ratio"
    );
    for (preset, h, w) in CASES {
        if preset != "tiny" {
            continue;
        }
        let cfg = ModelConfig::preset(preset).expect("preset");
        // The one-worker baseline runs on a one-thread pool too (its best setting: candle's
        // threads inside one tiny pair only add overhead).
        let est = flowloop::heads::Estimator::new(constant_net(&cfg, &Device::Cpu), &Device::Cpu);
        let single =
            flowloop::heads::Estimator::new(constant_net(&cfg, &Device::Cpu), &Device::Cpu)
                .with_threads(1)
                .expect("pool");
        let k = camera(h, w);
        let frames: Vec<image::RgbImage> = (0..41u32)
            .map(|i| {
                image::RgbImage::from_fn(w as u32, h as u32, |x, y| {
                    let v = ((x * 7 + y * 13 + i * 3) % 251) as u8;
                    image::Rgb([v, v.wrapping_mul(3), v.wrapping_add(i as u8)])
                })
            })
            .collect();
        let input: Vec<(&image::RgbImage, _)> = frames.iter().map(|f| (f, k)).collect();
        let rate = |est: &flowloop::heads::Estimator, workers: usize| {
            let _ = est
                .estimate_sequence(&input[..3], workers)
                .expect("warm-up");
            let t = Instant::now();
            let n = est
                .estimate_sequence(&input, workers)
                .expect("sequence")
                .len();
            n as f64 / t.elapsed().as_secs_f64()
        };
        let one = rate(&single, 1);
        let many = rate(&est, cores);
        println!("  {w}x{h}: {one:.2} {many:.2} {:.2}x", many / one);
    }
}

fn breakdown(_c: &mut Criterion) {
    stage_breakdown();
    sequence_throughput();
}

criterion_group!(benches, bench, breakdown);
criterion_main!(benches);
