//! `flowloop flow IMG0 IMG1 --out FLOW.flo`: optical flow (and relative pose) of an image pair.

use anyhow::{Context, Result, bail};
use candle_core::Device;
use flowloop::formats::{FlowField, read_flo, write_flo};
use flowloop::geometry::PinholeIntrinsics;
use flowloop::heads::{DualTaskNet, Estimator, ModelConfig};
use flowloop::input::{FrameImage, read_calibration_file};
use std::path::PathBuf;

/// Arguments of `flowloop flow`.
#[derive(clap::Args)]
pub struct Args {
    /// First image (flow goes from this one to the second).
    img0: PathBuf,
    /// Second image (same size).
    img1: PathBuf,
    /// Output Middlebury `.flo` file.
    #[arg(long)]
    out: PathBuf,
    /// Weight file (safetensors written by `flowloop train`); default: the shipped `tiny` weights.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Preset the weight file must have been trained with (`tiny` or `paper`).
    #[arg(long)]
    preset: Option<String>,
    /// Decoder iterations (default: the preset's).
    #[arg(long)]
    iters: Option<usize>,
    /// Resize the images to WxH (multiples of 8) for the network; default: pad to multiples of 8.
    #[arg(long, value_parser = parse_size)]
    size: Option<(u32, u32)>,
    /// Calibration file `fx fy cx cy` for the printed relative pose (default: 90 degrees
    /// horizontal field of view, principal point at the centre).
    #[arg(long)]
    calib: Option<PathBuf>,
    /// Threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Ground-truth `.flo` of the pair: also print the end-point error, and that of zero flow.
    #[arg(long)]
    gt: Option<PathBuf>,
}

/// Parses `WxH`.
pub fn parse_size(s: &str) -> std::result::Result<(u32, u32), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("expected WxH, got `{s}`"))?;
    let w: u32 = w.trim().parse().map_err(|e| format!("width `{w}`: {e}"))?;
    let h: u32 = h.trim().parse().map_err(|e| format!("height `{h}`: {e}"))?;
    Ok((w, h))
}

/// Loads the estimator for `weights` / `preset` (shared with other subcommands).
pub fn load_estimator(
    weights: Option<&std::path::Path>,
    preset: Option<&str>,
    device: &Device,
) -> Result<Estimator> {
    let cfg = preset.map(ModelConfig::preset).transpose()?;
    Ok(match weights {
        Some(w) => Estimator::load(w, cfg.as_ref(), device)?,
        None => Estimator::new(
            DualTaskNet::from_safetensors_bytes(
                flowloop::odometry::TINY_WEIGHTS,
                std::path::Path::new("<embedded weights/tiny.safetensors>"),
                cfg.as_ref(),
                device,
            )?,
            device,
        ),
    })
}

/// Runs `flowloop flow`.
pub fn run(args: Args) -> Result<()> {
    let device = Device::Cpu;
    let mut est = load_estimator(args.weights.as_deref(), args.preset.as_deref(), &device)?;
    if let Some(n) = args.iters {
        est = est.with_iters(n);
    }
    if let Some((w, h)) = args.size {
        est = est.with_input_size(w, h)?;
    }
    if let Some(t) = args.threads {
        est = est.with_threads(t)?;
    }
    let a = FrameImage::open(&args.img0)?.to_rgb();
    let b = FrameImage::open(&args.img1)?.to_rgb();
    if a.dimensions() != b.dimensions() {
        bail!(
            "{} is {}x{} but {} is {}x{}",
            args.img0.display(),
            a.width(),
            a.height(),
            args.img1.display(),
            b.width(),
            b.height()
        );
    }
    let (w, h) = a.dimensions();
    let k = match &args.calib {
        Some(c) => read_calibration_file(c, w, h)?,
        None => PinholeIntrinsics::new(
            f64::from(w) / 2.0,
            f64::from(w) / 2.0,
            f64::from(w) / 2.0,
            f64::from(h) / 2.0,
            w,
            h,
        )?,
    };
    let t = std::time::Instant::now();
    let r = est.estimate_images(&a, &b, &k)?;
    let dt = t.elapsed().as_secs_f64();
    write_flo(&args.out, &r.flow).with_context(|| format!("writing {}", args.out.display()))?;
    let tr = r.cam0_from_cam1.translation;
    let rv = flowloop::geometry::so3_log(&r.cam0_from_cam1.rotation);
    println!(
        "wrote {} ({w}x{h}) in {dt:.3} s; cam0_from_cam1: t (unit) = [{:.4} {:.4} {:.4}], \
         r (rad) = [{:.5} {:.5} {:.5}]",
        args.out.display(),
        tr.x,
        tr.y,
        tr.z,
        rv.x,
        rv.y,
        rv.z
    );
    if let Some(path) = &args.gt {
        let gt = read_flo(path)?;
        let epe = r.flow.epe(&gt, None).with_context(|| {
            format!(
                "{} is {}x{} with no known pixel, or not the pair's {w}x{h}",
                path.display(),
                gt.width,
                gt.height
            )
        })?;
        let zero = FlowField::zeros(gt.width, gt.height)
            .epe(&gt, None)
            .unwrap_or(f64::NAN);
        println!(
            "EPE {epe:.3} px against {} (zero flow: {zero:.3} px)",
            path.display()
        );
    }
    Ok(())
}
