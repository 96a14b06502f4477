//! The distilled place recognizer of paper B (ASHT-KD) on candle: APFormer teachers, the
//! DSFormer student, the distillation losses and their training.
//!
//! - [`VprNet`] (from `flowloop-nn`'s `vpr`): the two architectures and their configuration
//!   presets ([`VprNetConfig::teacher`], [`VprNetConfig::student`]);
//! - [`distill`] (from `flowloop-nn`): HWGQ, shared knowledge, best-teacher choice, attention
//!   transfer, soft/hard KD, mutual learning and matching losses;
//! - [`train`]: [`PlaceSource`] batches, [`TeacherSet`], [`StudentTrainer`];
//! - [`LearnedDescriber`]: a trained network as a [`Describer`] for the
//!   database, `flowloop vpr-eval` and the loop closer.
//!
//! # Weight files
//!
//! safetensors with tensor names equal to module paths (`student.stages.0.embed.weight`,
//! `teacher2.up.1.fuse.bias`, ...) and two metadata entries: `config` (the [`VprNetConfig`] as
//! JSON) and `prefixes` (comma-separated network prefixes in the file). See [`save_weights`] and
//! [`load_networks`].

pub mod session;
pub mod train;

pub use crate::flow::seeded_var_builder;
pub use flowloop_nn::vpr::distill;
pub use flowloop_nn::vpr::{
    Arch, NetOutput, VprNet, VprNetConfig, images_to_tensor, l2_normalize_rows, standardize,
};
pub use train::{
    KdMode, MixedSource, PlaceBank, PlaceBatch, PlaceSource, StepLosses, StudentTrainer,
    TeacherSet, TrainParams,
};

use super::{Describer, PlaceError};
use crate::input::FrameImage;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// The shipped student (`weights/vpr/student.safetensors`, 0.4 MB), compiled into the library
/// so that an installed binary needs no data files; [`LearnedDescriber::shipped_student`].
pub static STUDENT_WEIGHTS: &[u8] =
    include_bytes!("../../../../../weights/vpr/student.safetensors");

/// Default location of the shipped weights (in the source tree).
pub fn default_weights_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../weights/vpr")
}

/// Writes the variables of `varmap` whose names start with one of `prefixes` (followed by `.`)
/// to `path`, with the configuration in the metadata.
///
/// # Errors
/// [`PlaceError::Network`] if serialisation fails, [`PlaceError::Format`] on I/O failure.
pub fn save_weights(
    varmap: &VarMap,
    prefixes: &[&str],
    cfg: &VprNetConfig,
    path: &Path,
) -> Result<(), PlaceError> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| PlaceError::Network("variable map poisoned".into()))?;
    let mut names: Vec<&String> = data
        .keys()
        .filter(|k| prefixes.iter().any(|p| k.starts_with(&format!("{p}."))))
        .collect();
    names.sort();
    let tensors: Vec<(String, Tensor)> = names
        .iter()
        .map(|n| (n.to_string(), data[*n].as_tensor().clone()))
        .collect();
    let mut meta = HashMap::new();
    meta.insert(
        "config".to_string(),
        serde_json::to_string(cfg).map_err(|e| PlaceError::Network(e.to_string()))?,
    );
    meta.insert("prefixes".to_string(), prefixes.join(","));
    // candle's Tensor implements safetensors::View.
    safetensors::serialize_to_file(
        tensors.iter().map(|(n, t)| (n.as_str(), t)),
        Some(meta),
        path,
    )
    .map_err(|e| match e {
        safetensors::SafeTensorError::IoError(io) => {
            PlaceError::Format(crate::formats::FormatError::io(path, io))
        }
        other => PlaceError::Network(format!("{}: {other}", path.display())),
    })
}

/// Loads every network stored in a weight file written by [`save_weights`]: `(prefix, net)`
/// pairs in the file's prefix order.
///
/// # Errors
/// [`PlaceError::Format`] if the file cannot be read, [`PlaceError::Network`] naming the file
/// if it is not a flowloop VPR weight file or a tensor is missing or mis-shaped.
pub fn load_networks(path: &Path) -> Result<(VprNetConfig, Vec<(String, VprNet)>), PlaceError> {
    let bytes = std::fs::read(path).map_err(|e| crate::formats::FormatError::io(path, e))?;
    networks_from_bytes(&bytes, &path.display().to_string())
}

/// [`load_networks`] of the bytes of a weight file; `origin` names them in errors.
///
/// # Errors
/// [`PlaceError::Network`] naming `origin` as for [`load_networks`].
pub fn networks_from_bytes(
    bytes: &[u8],
    origin: &str,
) -> Result<(VprNetConfig, Vec<(String, VprNet)>), PlaceError> {
    let bad = |m: String| PlaceError::Network(format!("{origin}: {m}"));
    let (_, meta) =
        safetensors::SafeTensors::read_metadata(bytes).map_err(|e| bad(e.to_string()))?;
    let md = meta
        .metadata()
        .as_ref()
        .ok_or_else(|| bad("no metadata (not a flowloop VPR weight file)".into()))?;
    let cfg: VprNetConfig = serde_json::from_str(
        md.get("config")
            .ok_or_else(|| bad("metadata lacks 'config'".into()))?,
    )
    .map_err(|e| bad(format!("bad config: {e}")))?;
    let prefixes: Vec<String> = md
        .get("prefixes")
        .ok_or_else(|| bad("metadata lacks 'prefixes'".into()))?
        .split(',')
        .map(str::to_string)
        .collect();
    let dev = Device::Cpu;
    let tensors =
        candle_core::safetensors::load_buffer(bytes, &dev).map_err(|e| bad(e.to_string()))?;
    let vb = VarBuilder::from_tensors(tensors, DType::F32, &dev);
    let nets = prefixes
        .into_iter()
        .map(|p| {
            let net =
                VprNet::new(vb.pp(&p), &cfg).map_err(|e| bad(format!("network '{p}': {e}")))?;
            Ok((p, net))
        })
        .collect::<Result<Vec<_>, PlaceError>>()?;
    Ok((cfg, nets))
}

/// A network as a [`Describer`].
#[derive(Clone, Debug)]
pub struct LearnedDescriber {
    net: VprNet,
    name: String,
    batch: usize,
}

impl LearnedDescriber {
    /// Wraps `net`; `name` is reported by [`Describer::name`].
    pub fn new(net: VprNet, name: impl Into<String>) -> Self {
        Self {
            net,
            name: name.into(),
            batch: 64,
        }
    }

    /// The student of the weight file `path` (a file written by `flowloop train-vpr`; the
    /// shipped one is `weights/vpr/student.safetensors`, [`default_weights_dir`]), named
    /// `student`.
    ///
    /// # Errors
    /// [`PlaceError`] if the file cannot be read or holds no network named `student`.
    pub fn load_student(path: &Path) -> Result<Self, PlaceError> {
        let (_, nets) = load_networks(path)?;
        Self::student_of(nets, &path.display().to_string())
    }

    /// The shipped student ([`STUDENT_WEIGHTS`], compiled in).
    ///
    /// # Errors
    /// [`PlaceError::Network`] if the embedded file is not a student weight file (a build from
    /// a broken checkout).
    pub fn shipped_student() -> Result<Self, PlaceError> {
        let origin = "embedded weights/vpr/student.safetensors";
        let (_, nets) = networks_from_bytes(STUDENT_WEIGHTS, origin)?;
        Self::student_of(nets, origin)
    }

    fn student_of(nets: Vec<(String, VprNet)>, origin: &str) -> Result<Self, PlaceError> {
        nets.into_iter()
            .find(|(prefix, _)| prefix == "student")
            .map(|(_, net)| Self::new(net, "student"))
            .ok_or_else(|| PlaceError::Network(format!("{origin}: no network named 'student'")))
    }

    /// The network.
    pub fn net(&self) -> &VprNet {
        &self.net
    }

    fn run(&self, images: &[FrameImage]) -> Result<Vec<Vec<f32>>, PlaceError> {
        let cfg = self.net.config();
        let rgb: Vec<image::RgbImage> = images.iter().map(FrameImage::to_rgb).collect();
        let refs: Vec<&image::RgbImage> = rgb.iter().collect();
        let x = images_to_tensor(&refs, cfg.input_height, cfg.input_width, &Device::Cpu)
            .map_err(|e| PlaceError::Network(e.to_string()))?;
        let out = self
            .net
            .forward(&x)
            .map_err(|e| PlaceError::Network(e.to_string()))?;
        out.descriptor
            .to_vec2::<f32>()
            .map_err(|e| PlaceError::Network(e.to_string()))
    }
}

impl Describer for LearnedDescriber {
    fn name(&self) -> &str {
        &self.name
    }

    fn dim(&self) -> usize {
        self.net.config().descriptor_dim()
    }

    fn describe(&self, image: &FrameImage) -> Result<Vec<f32>, PlaceError> {
        self.run(std::slice::from_ref(image))?
            .into_iter()
            .next()
            .ok_or_else(|| PlaceError::Network("empty network output".into()))
    }

    fn describe_batch(&self, images: &[FrameImage]) -> Result<Vec<Vec<f32>>, PlaceError> {
        let mut out = Vec::with_capacity(images.len());
        for chunk in images.chunks(self.batch.max(1)) {
            out.extend(self.run(chunk)?);
        }
        Ok(out)
    }
}

/// The triple head's place descriptor (paper A's MixVPR branch on the shared flow backbone) as a
/// [`Describer`]: images are resized to `width x height` (multiples of 8), mapped to `[-1, 1]`
/// and run through the backbone's feature path and the mixer. The pipeline's alternative to the
/// separate distilled student.
#[derive(Clone, Debug)]
pub struct TripleHeadDescriber {
    net: crate::heads::DualTaskNet,
    width: u32,
    height: u32,
}

impl TripleHeadDescriber {
    /// Wraps `net` at the network input size `width x height`.
    ///
    /// # Errors
    /// [`PlaceError::Params`] if a side is zero or not a multiple of 8.
    pub fn new(
        net: crate::heads::DualTaskNet,
        width: u32,
        height: u32,
    ) -> Result<Self, PlaceError> {
        if width == 0 || height == 0 || !width.is_multiple_of(8) || !height.is_multiple_of(8) {
            return Err(PlaceError::Params(format!(
                "triple-head input {width}x{height}: sides must be positive multiples of 8"
            )));
        }
        Ok(Self { net, width, height })
    }

    /// The embedded `tiny` weights ([`crate::odometry::TINY_WEIGHTS`]) at 128 x 96, the size of
    /// their place-recognition training batches.
    ///
    /// # Errors
    /// [`PlaceError::Network`] if the embedded weights do not load.
    pub fn shipped() -> Result<Self, PlaceError> {
        let net = crate::heads::DualTaskNet::from_safetensors_bytes(
            crate::odometry::TINY_WEIGHTS,
            Path::new("<embedded weights/tiny.safetensors>"),
            None,
            &Device::Cpu,
        )
        .map_err(|e| PlaceError::Network(e.to_string()))?;
        Self::new(net, 128, 96)
    }
}

impl Describer for TripleHeadDescriber {
    fn name(&self) -> &str {
        "triple"
    }

    fn dim(&self) -> usize {
        self.net.config().heads.descriptor_dim()
    }

    fn describe(&self, image: &FrameImage) -> Result<Vec<f32>, PlaceError> {
        self.describe_batch(std::slice::from_ref(image))?
            .into_iter()
            .next()
            .ok_or_else(|| PlaceError::Network("empty network output".into()))
    }

    fn describe_batch(&self, images: &[FrameImage]) -> Result<Vec<Vec<f32>>, PlaceError> {
        let err = |e: candle_core::Error| PlaceError::Network(e.to_string());
        let mut out = Vec::with_capacity(images.len());
        for chunk in images.chunks(32) {
            let tensors = chunk
                .iter()
                .map(|img| {
                    let rgb = image::imageops::resize(
                        &img.to_rgb(),
                        self.width,
                        self.height,
                        image::imageops::FilterType::Triangle,
                    );
                    crate::heads::frame_to_tensor(&rgb, &Device::Cpu)
                })
                .collect::<candle_core::Result<Vec<_>>>()
                .map_err(err)?;
            let batch = Tensor::stack(&tensors, 0).map_err(err)?;
            let d = self.net.descriptors(&batch).map_err(err)?;
            out.extend(d.to_vec2::<f32>().map_err(err)?);
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    /// A weight file whose metadata holds `cfg` over the tensors of a valid student.
    fn weights_with_config(cfg: &VprNetConfig, path: &Path) {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        VprNet::new(vb.pp("student"), &VprNetConfig::student()).unwrap();
        save_weights(&varmap, &["student"], cfg, path).unwrap();
    }

    #[test]
    fn zero_window_in_metadata_is_an_error_not_a_panic() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("w.safetensors");
        let good = VprNetConfig::student();
        weights_with_config(&good, &path);
        let (cfg, nets) = load_networks(&path).unwrap();
        assert_eq!((cfg, nets.len()), (good.clone(), 1));
        for (field, bad) in [
            (
                "window",
                VprNetConfig {
                    window: 0,
                    ..good.clone()
                },
            ),
            (
                "sr",
                VprNetConfig {
                    sr: vec![4, 0, 1],
                    ..good.clone()
                },
            ),
            (
                "input",
                VprNetConfig {
                    input_height: 0,
                    ..good.clone()
                },
            ),
            (
                "stages",
                VprNetConfig {
                    dims: vec![16; 70],
                    depths: vec![1; 70],
                    heads: vec![1; 70],
                    sr: vec![1; 70],
                    ..good.clone()
                },
            ),
            (
                "too large",
                VprNetConfig {
                    mlp_ratio: usize::MAX,
                    ..good.clone()
                },
            ),
        ] {
            weights_with_config(&bad, &path);
            let e = load_networks(&path).unwrap_err().to_string();
            assert!(
                e.contains("w.safetensors") && e.contains(field),
                "{field}: {e}"
            );
        }
    }
}
