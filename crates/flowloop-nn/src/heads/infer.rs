//! Inference: flow, relative pose (up to scale) and place descriptor for frame pairs.
//!
//! Frames of any size are either resized to a fixed network input size (intrinsics resized
//! with them, flow resampled back and rescaled to the frame's pixels) or, by default, padded
//! on the right and bottom (edge replication, as RAFT's `InputPadder`) to multiples of 8 and
//! the flow cropped back.

use super::ModelConfig;
use super::net::DualTaskNet;
use super::train::se3_from_prediction;
use crate::flow::{EncodedImage, FlowError};
use candle_core::{Device, Tensor};
use flowloop_geometry::{PinholeIntrinsics, Se3};
use flowloop_io::formats::FlowField;
use flowloop_io::input::Frame;
use std::path::Path;

/// An RGB image as a `[3, H, W]` tensor with values `2 v / 255 - 1`.
///
/// # Errors
/// Candle errors.
pub fn frame_to_tensor(img: &image::RgbImage, dev: &Device) -> candle_core::Result<Tensor> {
    let (w, h) = img.dimensions();
    let (w, h) = (w as usize, h as usize);
    let raw = img.as_raw();
    let mut v = vec![0f32; 3 * w * h];
    for (i, px) in raw.chunks_exact(3).enumerate() {
        for c in 0..3 {
            v[c * w * h + i] = f32::from(px[c]) * (2.0 / 255.0) - 1.0;
        }
    }
    Tensor::from_vec(v, (3, h, w), dev)
}

/// A network batch, the images' size and the network input size.
type Prepared = (Tensor, (u32, u32), (u32, u32));

/// What the estimator returns for one pair.
#[derive(Clone, Debug)]
pub struct PairEstimate {
    /// Flow from frame 0 to frame 1 at frame 0's size (pixels).
    pub flow: FlowField,
    /// `cam0_from_cam1` with a unit-length translation (the scale is unobservable).
    pub cam0_from_cam1: Se3,
    /// L2-normalised place descriptor of frame 0.
    pub descriptor0: Vec<f32>,
}

/// A frame run through the network's encoder once, for any number of pairs (in a video each
/// frame is the second frame of one pair and the first of the next, so the stream costs one
/// encoder pass per pair instead of two).
#[derive(Clone, Debug)]
pub struct EncodedFrame {
    encoded: EncodedImage,
    /// Image size.
    size: (u32, u32),
    /// Network input size.
    net_size: (u32, u32),
    /// Camera at the image size.
    intrinsics: PinholeIntrinsics,
}

impl EncodedFrame {
    /// The image size `(w, h)`.
    pub fn size(&self) -> (u32, u32) {
        self.size
    }
}

/// Runs a [`DualTaskNet`] on frame pairs.
pub struct Estimator {
    net: DualTaskNet,
    device: Device,
    iters: usize,
    input_size: Option<(u32, u32)>,
    pool: Option<rayon::ThreadPool>,
}

impl std::fmt::Debug for Estimator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Estimator")
            .field("iters", &self.iters)
            .field("input_size", &self.input_size)
            .finish()
    }
}

impl Estimator {
    /// An estimator around `net` with the configuration's default iteration count.
    pub fn new(net: DualTaskNet, device: &Device) -> Self {
        let iters = net.config().flow.decoder.iters;
        Self {
            net,
            device: device.clone(),
            iters,
            input_size: None,
            pool: None,
        }
    }

    /// Loads weights from a safetensors file (the configuration stored in it is used; `cfg`, if
    /// given, must match it).
    ///
    /// # Errors
    /// [`FlowError::Weights`] naming a missing or mis-shaped tensor, [`FlowError::Io`].
    pub fn load(
        path: &Path,
        cfg: Option<&ModelConfig>,
        device: &Device,
    ) -> Result<Self, FlowError> {
        Ok(Self::new(DualTaskNet::load(path, cfg, device)?, device))
    }

    /// Sets the number of decoder iterations.
    pub fn with_iters(mut self, iters: usize) -> Self {
        self.iters = iters.max(1);
        self
    }

    /// Resizes every frame to `width x height` (multiples of 8) before the network.
    ///
    /// # Errors
    /// [`FlowError::Input`] if a side is not a positive multiple of 8.
    pub fn with_input_size(mut self, width: u32, height: u32) -> Result<Self, FlowError> {
        if width == 0 || height == 0 || !width.is_multiple_of(8) || !height.is_multiple_of(8) {
            return Err(FlowError::Input(format!(
                "network input size {width}x{height} must be positive multiples of 8"
            )));
        }
        self.input_size = Some((width, height));
        Ok(self)
    }

    /// The network input size frames are resized to (`None`: padded to multiples of 8).
    pub fn input_size(&self) -> Option<(u32, u32)> {
        self.input_size
    }

    /// Runs the network on a dedicated pool of `threads` threads.
    ///
    /// # Errors
    /// [`FlowError::Input`] if the pool cannot be built.
    pub fn with_threads(mut self, threads: usize) -> Result<Self, FlowError> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads.max(1))
            .build()
            .map_err(|e| FlowError::Input(format!("cannot build a thread pool: {e}")))?;
        self.pool = Some(pool);
        Ok(self)
    }

    /// The network.
    pub fn net(&self) -> &DualTaskNet {
        &self.net
    }

    /// Flow, motion and descriptor for one pair of frames (same size, same camera).
    ///
    /// # Errors
    /// [`FlowError::Input`] for frames of different sizes; tensor errors.
    pub fn estimate(&self, frame0: &Frame, frame1: &Frame) -> Result<PairEstimate, FlowError> {
        let mut v = self.estimate_batch(&[(frame0, frame1)])?;
        v.pop()
            .ok_or_else(|| FlowError::Input("empty batch result".into()))
    }

    /// As [`Estimator::estimate`] on RGB images with their intrinsics.
    ///
    /// # Errors
    /// As [`Estimator::estimate`].
    pub fn estimate_images(
        &self,
        img0: &image::RgbImage,
        img1: &image::RgbImage,
        intrinsics: &PinholeIntrinsics,
    ) -> Result<PairEstimate, FlowError> {
        let mut v = self.run(&[(img0.clone(), img1.clone(), *intrinsics)])?;
        v.pop()
            .ok_or_else(|| FlowError::Input("empty batch result".into()))
    }

    /// Encodes one frame for [`Estimator::estimate_encoded`].
    ///
    /// # Errors
    /// Tensor errors.
    pub fn encode(
        &self,
        image: &image::RgbImage,
        intrinsics: &PinholeIntrinsics,
    ) -> Result<EncodedFrame, FlowError> {
        self.install(|| self.encode_here(image, intrinsics))
    }

    /// [`Estimator::encode`] on the calling thread's pool.
    fn encode_here(
        &self,
        image: &image::RgbImage,
        intrinsics: &PinholeIntrinsics,
    ) -> Result<EncodedFrame, FlowError> {
        let (t, size, net_size) = self.prepare(std::slice::from_ref(image))?;
        Ok(EncodedFrame {
            encoded: self.net.flow_net().encode(&t)?,
            size,
            net_size,
            intrinsics: *intrinsics,
        })
    }

    /// Flow, motion and descriptor for a pair of encoded frames (same size; frame 0's camera is
    /// used for the intrinsics layer).
    ///
    /// # Errors
    /// [`FlowError::Input`] for frames of different sizes; tensor errors.
    pub fn estimate_encoded(
        &self,
        frame0: &EncodedFrame,
        frame1: &EncodedFrame,
    ) -> Result<PairEstimate, FlowError> {
        self.install(|| self.estimate_encoded_here(frame0, frame1))
    }

    /// [`Estimator::estimate_encoded`] on the calling thread's pool.
    fn estimate_encoded_here(
        &self,
        frame0: &EncodedFrame,
        frame1: &EncodedFrame,
    ) -> Result<PairEstimate, FlowError> {
        check_same_size(frame0, frame1)?;
        let (w, h) = frame0.size;
        let (nw, nh) = frame0.net_size;
        let cam = if (nw, nh) != (w, h) {
            frame0.intrinsics.resized(nw, nh)
        } else {
            frame0.intrinsics
        };
        let intr = self
            .net
            .intrinsics_input(&[cam], nh as usize, nw as usize, &self.device)?;
        let out =
            self.net
                .forward_encoded(&frame0.encoded, &frame1.encoded, &intr, self.iters, false)?;
        let mut v = self.estimates(&out, frame0.size, frame0.net_size)?;
        v.pop()
            .ok_or_else(|| FlowError::Input("empty batch result".into()))
    }

    /// The flow alone (frame 0 to frame 1, at frame 0's size) of a pair of encoded frames: the
    /// backbone without the pose and place heads, for callers that only need the flow (the
    /// learned odometry's LK seeds).
    ///
    /// # Errors
    /// [`FlowError::Input`] for frames of different sizes; tensor errors.
    pub fn flow_encoded(
        &self,
        frame0: &EncodedFrame,
        frame1: &EncodedFrame,
    ) -> Result<FlowField, FlowError> {
        self.install(|| {
            check_same_size(frame0, frame1)?;
            let flow = self.net.flow_net().flow_from_encoded(
                &frame0.encoded,
                &frame1.encoded,
                self.iters,
                false,
            )?;
            self.flow_fields(&flow, frame0.size, frame0.net_size)?
                .pop()
                .ok_or_else(|| FlowError::Input("empty batch result".into()))
        })
    }

    /// Estimates for every consecutive pair `(i, i + 1)` of `frames` (one size), with up to
    /// `workers` pairs in flight on as many threads, each frame encoded once.
    ///
    /// Each worker runs its pairs on a pool of one thread, so the parallelism is across pairs
    /// (the `tiny` network's operations are too small to gain from threads inside one pair).
    /// candle's element-wise operations share one process-wide pool; start the process with
    /// `CANDLE_NUM_THREADS=1` so the workers do not queue on it. `workers = 1` is the plain
    /// streaming loop.
    ///
    /// # Errors
    /// [`FlowError::Input`] for mixed sizes or a thread failure; tensor errors (the first one).
    pub fn estimate_sequence(
        &self,
        frames: &[(&image::RgbImage, PinholeIntrinsics)],
        workers: usize,
    ) -> Result<Vec<PairEstimate>, FlowError> {
        use std::sync::OnceLock;
        use std::sync::atomic::{AtomicUsize, Ordering};
        let pairs = frames.len().saturating_sub(1);
        if pairs == 0 {
            return Ok(Vec::new());
        }
        let encoded: Vec<OnceLock<Result<EncodedFrame, String>>> =
            (0..frames.len()).map(|_| OnceLock::new()).collect();
        let get = |i: usize| -> Result<&EncodedFrame, FlowError> {
            encoded[i]
                .get_or_init(|| {
                    self.encode_here(frames[i].0, &frames[i].1)
                        .map_err(|e| e.to_string())
                })
                .as_ref()
                .map_err(|e| FlowError::Input(format!("frame {i}: {e}")))
        };
        let next = AtomicUsize::new(0);
        let work = || -> Result<Vec<(usize, PairEstimate)>, FlowError> {
            let mut done = Vec::new();
            loop {
                let p = next.fetch_add(1, Ordering::Relaxed);
                if p >= pairs {
                    return Ok(done);
                }
                let est = self.estimate_encoded_here(get(p)?, get(p + 1)?)?;
                done.push((p, est));
            }
        };
        let workers = workers.clamp(1, pairs);
        let mut all = if workers == 1 {
            self.install(work)?
        } else {
            let results: Vec<Result<Vec<(usize, PairEstimate)>, FlowError>> =
                std::thread::scope(|s| {
                    let handles: Vec<_> = (0..workers)
                        .map(|_| {
                            s.spawn(|| {
                                let pool = rayon::ThreadPoolBuilder::new()
                                    .num_threads(1)
                                    .build()
                                    .map_err(|e| {
                                    FlowError::Input(format!("cannot build a thread pool: {e}"))
                                })?;
                                pool.install(work)
                            })
                        })
                        .collect();
                    handles
                        .into_iter()
                        .map(|h| {
                            h.join().unwrap_or_else(|_| {
                                Err(FlowError::Input("a worker thread panicked".into()))
                            })
                        })
                        .collect()
                });
            let mut all = Vec::with_capacity(pairs);
            for r in results {
                all.extend(r?);
            }
            all
        };
        all.sort_by_key(|(p, _)| *p);
        Ok(all.into_iter().map(|(_, e)| e).collect())
    }

    /// Runs `f` on the estimator's pool, if it has one.
    fn install<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        match &self.pool {
            Some(p) => p.install(f),
            None => f(),
        }
    }

    /// Flow, motion and descriptor for a batch of pairs, all of one size, in one network call.
    ///
    /// # Errors
    /// [`FlowError::Input`] for mixed sizes; tensor errors.
    pub fn estimate_batch(
        &self,
        pairs: &[(&Frame, &Frame)],
    ) -> Result<Vec<PairEstimate>, FlowError> {
        let items: Vec<_> = pairs
            .iter()
            .map(|(a, b)| (a.image.to_rgb(), b.image.to_rgb(), a.intrinsics))
            .collect();
        self.run(&items)
    }

    /// L2-normalised place descriptors of frames (all of one size).
    ///
    /// # Errors
    /// [`FlowError::Input`] for mixed sizes; tensor errors.
    pub fn descriptors(&self, frames: &[&Frame]) -> Result<Vec<Vec<f32>>, FlowError> {
        let imgs: Vec<image::RgbImage> = frames.iter().map(|f| f.image.to_rgb()).collect();
        let work = || -> Result<Vec<Vec<f32>>, FlowError> {
            let (t, _, _) = self.prepare(&imgs)?;
            Ok(self.net.descriptors(&t)?.to_vec2::<f32>()?)
        };
        match &self.pool {
            Some(p) => p.install(work),
            None => work(),
        }
    }

    /// Images to a network batch `[B, 3, H', W']`, with the image size and the network size.
    fn prepare(&self, imgs: &[image::RgbImage]) -> Result<Prepared, FlowError> {
        let first = imgs
            .first()
            .ok_or_else(|| FlowError::Input("no images".into()))?;
        let (w, h) = first.dimensions();
        if imgs.iter().any(|i| i.dimensions() != (w, h)) {
            return Err(FlowError::Input(
                "all images of a batch must have the same size".into(),
            ));
        }
        let mut ts = Vec::with_capacity(imgs.len());
        let net_size = match self.input_size {
            Some((nw, nh)) => {
                for im in imgs {
                    let r = if (nw, nh) == (w, h) {
                        im.clone()
                    } else {
                        image::imageops::resize(im, nw, nh, image::imageops::FilterType::Triangle)
                    };
                    ts.push(frame_to_tensor(&r, &self.device)?);
                }
                (nw, nh)
            }
            None => {
                let (pw, ph) = (w.div_ceil(8) * 8, h.div_ceil(8) * 8);
                for im in imgs {
                    let t = frame_to_tensor(im, &self.device)?;
                    let t = t.pad_with_same(1, 0, (ph - h) as usize)?.pad_with_same(
                        2,
                        0,
                        (pw - w) as usize,
                    )?;
                    ts.push(t);
                }
                (pw, ph)
            }
        };
        Ok((Tensor::stack(&ts, 0)?, (w, h), net_size))
    }

    fn run(
        &self,
        items: &[(image::RgbImage, image::RgbImage, PinholeIntrinsics)],
    ) -> Result<Vec<PairEstimate>, FlowError> {
        let work = || self.run_inner(items);
        match &self.pool {
            Some(p) => p.install(work),
            None => work(),
        }
    }

    fn run_inner(
        &self,
        items: &[(image::RgbImage, image::RgbImage, PinholeIntrinsics)],
    ) -> Result<Vec<PairEstimate>, FlowError> {
        if items.is_empty() {
            return Ok(Vec::new());
        }
        let mut all: Vec<image::RgbImage> = items.iter().map(|i| i.0.clone()).collect();
        all.extend(items.iter().map(|i| i.1.clone()));
        let (t, (w, h), (nw, nh)) = self.prepare(&all)?;
        let b = items.len();
        let t0 = t.narrow(0, 0, b)?;
        let t1 = t.narrow(0, b, b)?;
        let resized = self.input_size.is_some() && (nw, nh) != (w, h);
        let cams: Vec<PinholeIntrinsics> = items
            .iter()
            .map(|i| if resized { i.2.resized(nw, nh) } else { i.2 })
            .collect();
        let intr = self
            .net
            .intrinsics_input(&cams, nh as usize, nw as usize, &self.device)?;
        let out = self.net.forward(&t0, &t1, &intr, self.iters, false)?;
        self.estimates(&out, (w, h), (nw, nh))
    }

    /// The network output of a batch as estimates at the image size `(w, h)` (flow resampled
    /// from the network size `(nw, nh)` when the frames were resized, cropped when padded).
    fn estimates(
        &self,
        out: &super::PairOutput,
        size: (u32, u32),
        net_size: (u32, u32),
    ) -> Result<Vec<PairEstimate>, FlowError> {
        let flows = self.flow_fields(&out.flow, size, net_size)?;
        let pose = out.pose.to_vec2::<f32>()?;
        let desc = out.descriptor0.to_vec2::<f32>()?;
        let std = self.net.config().heads.pose_std;
        Ok(flows
            .into_iter()
            .zip(pose.iter().zip(desc))
            .map(|(flow, (pose, descriptor0))| PairEstimate {
                flow,
                cam0_from_cam1: se3_from_prediction(pose, &std),
                descriptor0,
            })
            .collect())
    }

    /// The final flow of every pair of a batch at the frames' size `(w, h)`: resampled (and its
    /// vectors scaled) from the network's input size `(nw, nh)`, or cropped from the padded input.
    fn flow_fields(
        &self,
        flow: &crate::flow::FlowOutput,
        (w, h): (u32, u32),
        (nw, nh): (u32, u32),
    ) -> Result<Vec<FlowField>, FlowError> {
        let resized = self.input_size.is_some() && (nw, nh) != (w, h);
        let flow = flow.final_flow()?.to_dtype(candle_core::DType::F32)?;
        let flow = if resized {
            let f = crate::flow::nn::resample2d(&flow, h as usize, w as usize)?;
            let su = f64::from(w) / f64::from(nw);
            let sv = f64::from(h) / f64::from(nh);
            Tensor::cat(&[(f.narrow(1, 0, 1)? * su)?, (f.narrow(1, 1, 1)? * sv)?], 1)?
        } else {
            flow.narrow(2, 0, h as usize)?
                .narrow(3, 0, w as usize)?
                .contiguous()?
        };
        let (wu, hu) = (w as usize, h as usize);
        let b = flow.dim(0)?;
        let mut res = Vec::with_capacity(b);
        for i in 0..b {
            let fi = flow.get(i)?.flatten_all()?.to_vec1::<f32>()?;
            let mut ff = FlowField::zeros(wu, hu);
            for p in 0..wu * hu {
                ff.data[2 * p] = fi[p];
                ff.data[2 * p + 1] = fi[wu * hu + p];
            }
            res.push(ff);
        }
        Ok(res)
    }
}

/// An error unless the two encoded frames have the same size (and network input size).
fn check_same_size(frame0: &EncodedFrame, frame1: &EncodedFrame) -> Result<(), FlowError> {
    if frame0.size != frame1.size || frame0.net_size != frame1.net_size {
        return Err(FlowError::Input(format!(
            "encoded frames of different sizes: {:?} and {:?}",
            frame0.size, frame1.size
        )));
    }
    Ok(())
}
