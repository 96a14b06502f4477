//! The generic embedding of paper C section 4.1: image -> descriptor -> class-probability map ->
//! sparse reciprocal-rank feature, the input of every robot's place classifier.
//!
//! Paper C embeds an image by a scene-graph network trained on a separate session, whose output
//! is a class-probability map (CPM) over the `|C|` place classes, and feeds classifiers with its
//! sparse k-hot reciprocal-rank feature (RRF). This module keeps that cascade with two parts:
//!
//! 1. An [`ImageDescriptor`]: any global image descriptor. The place-recognition module's
//!    descriptors implement it where present; until then the stand-in is
//!    [`GradientHistogram`], a HOG-like descriptor (gray image resized to `width x height`,
//!    central-difference gradients, magnitude-weighted histograms of unsigned orientation in
//!    `bins` bins per `cell x cell` block, each cell's histogram L2-normalised and
//!    square-rooted, the whole vector L2-normalised). Normalising per cell makes it insensitive to
//!    the global illumination changes between day, dusk, night and winter sessions.
//!    [`PlaceDescriber`] adapts any place-recognition [`Describer`] (`flowloop continual
//!    --descriptor raw` uses the thumbnail baseline).
//! 2. A [`ClassProbabilityMap`] built from one *embedding session* that takes no other part in
//!    the experiment (paper C: "one session for embedding model training"). It scores class `c`
//!    by `s_c(d) = max_i cos(d, e_i)` over the embedding session's descriptors `e_i` whose
//!    position falls in cell `c` (`-inf` for a cell the session never visited); the CPM is
//!    `softmax(s / tau)`. The classifier input is `f_RR(CPM)` with `k = 10` (paper C section 5.1
//!    item 7); since the RRF depends only on the order of the entries, it is computed from `s`
//!    directly and `tau` never matters.

use super::sampling::reciprocal_rank;
use super::{Batch, ContinualError};
use flowloop::input::FrameImage;
use flowloop::place_recognition::Describer;
use nalgebra::DMatrix;

/// A global image descriptor.
pub trait ImageDescriptor: Send + Sync {
    /// Short name (stored with cached descriptors; a different name invalidates the cache).
    fn name(&self) -> String;
    /// Descriptor dimension.
    fn dim(&self) -> usize;
    /// Describes one image.
    ///
    /// # Errors
    /// [`ContinualError::Data`] if the image cannot be described (e.g. empty).
    fn describe(&self, image: &FrameImage) -> Result<Vec<f32>, ContinualError>;
}

/// HOG-like gradient-orientation histograms (the stand-in descriptor; see the module docs).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GradientHistogram {
    /// Width the image is resized to, pixels.
    pub width: u32,
    /// Height the image is resized to, pixels.
    pub height: u32,
    /// Cell side, pixels.
    pub cell: u32,
    /// Orientation bins over `[0, pi)`.
    pub bins: usize,
}

impl Default for GradientHistogram {
    /// 64 x 48 pixels, 8-pixel cells, 8 bins: 8 x 6 x 8 = 384 dimensions.
    fn default() -> Self {
        Self {
            width: 64,
            height: 48,
            cell: 8,
            bins: 8,
        }
    }
}

/// Any descriptor of the place-recognition module ([`Describer`]: the raw thumbnail baseline, the
/// learned students and teachers) as an [`ImageDescriptor`] of this module.
///
/// The cache key of rendered sessions holds [`ImageDescriptor::name`], so `name` must identify
/// the model *and its parameters*; [`PlaceDescriber::new`] uses `place-NAME-DIM`, and
/// [`PlaceDescriber::with_name`] sets a finer one (e.g. the weights file).
pub struct PlaceDescriber<D> {
    inner: D,
    name: String,
}

impl<D: Describer> PlaceDescriber<D> {
    /// Wraps `inner`, named `place-NAME-DIM`.
    pub fn new(inner: D) -> Self {
        let name = format!("place-{}-{}", inner.name(), inner.dim());
        Self { inner, name }
    }

    /// Wraps `inner` under an explicit name.
    pub fn with_name(inner: D, name: impl Into<String>) -> Self {
        Self {
            inner,
            name: name.into(),
        }
    }
}

impl<D: Describer> ImageDescriptor for PlaceDescriber<D> {
    fn name(&self) -> String {
        self.name.clone()
    }

    fn dim(&self) -> usize {
        self.inner.dim()
    }

    fn describe(&self, image: &FrameImage) -> Result<Vec<f32>, ContinualError> {
        let d = self.inner.describe(image)?;
        if d.len() != self.inner.dim() {
            return Err(ContinualError::Shape(format!(
                "descriptor `{}` returned {} values, its dimension is {}",
                self.name,
                d.len(),
                self.inner.dim()
            )));
        }
        Ok(d)
    }
}

impl GradientHistogram {
    fn cells(&self) -> (usize, usize) {
        let c = self.cell.max(1);
        ((self.width / c) as usize, (self.height / c) as usize)
    }
}

impl ImageDescriptor for GradientHistogram {
    fn name(&self) -> String {
        format!(
            "hog{}x{}c{}b{}",
            self.width, self.height, self.cell, self.bins
        )
    }

    fn dim(&self) -> usize {
        let (cx, cy) = self.cells();
        cx * cy * self.bins
    }

    fn describe(&self, image: &FrameImage) -> Result<Vec<f32>, ContinualError> {
        if image.width() == 0 || image.height() == 0 || self.dim() == 0 {
            return Err(ContinualError::Data(format!(
                "cannot describe a {}x{} image with {self:?}",
                image.width(),
                image.height()
            )));
        }
        let gray = image.to_gray();
        let small = image::imageops::resize(
            &gray,
            self.width,
            self.height,
            image::imageops::FilterType::Triangle,
        );
        let (w, h) = (self.width as usize, self.height as usize);
        let px = |x: usize, y: usize| f32::from(small.get_pixel(x as u32, y as u32).0[0]) / 255.0;
        let (cx, cy) = self.cells();
        let cell = self.cell.max(1) as usize;
        let mut d = vec![0.0f32; self.dim()];
        for y in 0..h {
            for x in 0..w {
                let gx = px((x + 1).min(w - 1), y) - px(x.saturating_sub(1), y);
                let gy = px(x, (y + 1).min(h - 1)) - px(x, y.saturating_sub(1));
                let mag = (gx * gx + gy * gy).sqrt();
                if mag == 0.0 {
                    continue;
                }
                let (ix, iy) = (x / cell, y / cell);
                if ix >= cx || iy >= cy {
                    continue;
                }
                let ang = gy.atan2(gx).rem_euclid(std::f32::consts::PI);
                let t = ang / std::f32::consts::PI * self.bins as f32;
                // Linear interpolation between the two nearest bin centres (circular).
                let t = t - 0.5;
                let b0 = t.floor();
                let frac = t - b0;
                let nb = self.bins as i64;
                let i0 = (b0 as i64).rem_euclid(nb) as usize;
                let i1 = (b0 as i64 + 1).rem_euclid(nb) as usize;
                let base = (iy * cx + ix) * self.bins;
                d[base + i0] += mag * (1.0 - frac);
                d[base + i1] += mag * frac;
            }
        }
        for c in d.chunks_mut(self.bins) {
            let n = c.iter().map(|v| v * v).sum::<f32>().sqrt() + 1e-3;
            for v in c.iter_mut() {
                *v = (*v / n).sqrt();
            }
        }
        l2_normalise(&mut d);
        Ok(d)
    }
}

/// Scales `v` to unit L2 norm (left unchanged when zero).
pub fn l2_normalise(v: &mut [f32]) {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if n > 0.0 {
        for x in v.iter_mut() {
            *x /= n;
        }
    }
}

/// The generic embedding model: per-class nearest-neighbour scores against an embedding session,
/// turned into a sparse k-hot RRF (see the module docs).
#[derive(Clone, Debug)]
pub struct ClassProbabilityMap {
    /// Unit-norm reference descriptors, one per row.
    refs: DMatrix<f32>,
    /// Class of each reference row.
    ref_class: Vec<usize>,
    num_classes: usize,
    k: usize,
}

impl ClassProbabilityMap {
    /// Builds the model from the embedding session's descriptors and their classes.
    ///
    /// # Errors
    /// [`ContinualError::Shape`] if the counts differ or a class is out of range;
    /// [`ContinualError::Data`] if there are no descriptors.
    pub fn new(
        descriptors: &Batch,
        classes: &[usize],
        num_classes: usize,
        k: usize,
    ) -> Result<Self, ContinualError> {
        if descriptors.rows() != classes.len() {
            return Err(ContinualError::Shape(format!(
                "{} descriptors with {} classes",
                descriptors.rows(),
                classes.len()
            )));
        }
        if descriptors.is_empty() {
            return Err(ContinualError::Data(
                "the embedding session has no descriptors".into(),
            ));
        }
        if let Some(&c) = classes.iter().find(|&&c| c >= num_classes) {
            return Err(ContinualError::Shape(format!(
                "class {c} is not below {num_classes}"
            )));
        }
        let mut refs = DMatrix::<f32>::zeros(descriptors.rows(), descriptors.dim());
        for (i, row) in descriptors.iter().enumerate() {
            let mut r = row.to_vec();
            l2_normalise(&mut r);
            for (j, v) in r.into_iter().enumerate() {
                refs[(i, j)] = v;
            }
        }
        Ok(Self {
            refs,
            ref_class: classes.to_vec(),
            num_classes,
            k,
        })
    }

    /// Number of place classes `|C|` (the embedding dimension).
    pub fn num_classes(&self) -> usize {
        self.num_classes
    }

    /// Classes the embedding session visited, ascending.
    pub fn covered_classes(&self) -> Vec<usize> {
        let mut c = self.ref_class.clone();
        c.sort_unstable();
        c.dedup();
        c
    }

    /// Per-class scores `s_c` (rows = queries; `-inf` for unvisited classes).
    ///
    /// # Errors
    /// [`ContinualError::Shape`] if the descriptor dimension differs from the references'.
    pub fn scores(&self, descriptors: &Batch) -> Result<Batch, ContinualError> {
        if descriptors.dim() != self.refs.ncols() {
            return Err(ContinualError::Shape(format!(
                "descriptors of dimension {} for an embedding of dimension {}",
                descriptors.dim(),
                self.refs.ncols()
            )));
        }
        let mut out = Vec::with_capacity(descriptors.rows() * self.num_classes);
        let rows: Vec<&[f32]> = descriptors.iter().collect();
        for chunk in rows.chunks(512) {
            // q: dim x m, unit columns.
            let mut q = DMatrix::<f32>::zeros(self.refs.ncols(), chunk.len());
            for (j, r) in chunk.iter().enumerate() {
                let mut r = r.to_vec();
                l2_normalise(&mut r);
                for (i, v) in r.into_iter().enumerate() {
                    q[(i, j)] = v;
                }
            }
            let sim = &self.refs * q; // n_refs x m
            for j in 0..chunk.len() {
                let mut s = vec![f32::NEG_INFINITY; self.num_classes];
                for (i, &c) in self.ref_class.iter().enumerate() {
                    s[c] = s[c].max(sim[(i, j)]);
                }
                out.extend(s);
            }
        }
        Batch::new(self.num_classes, out)
    }

    /// The classifier inputs `f_RR(CPM)` of a batch of descriptors.
    ///
    /// # Errors
    /// As [`ClassProbabilityMap::scores`].
    pub fn embed(&self, descriptors: &Batch) -> Result<Batch, ContinualError> {
        let s = self.scores(descriptors)?;
        let mut out = Vec::with_capacity(s.as_slice().len());
        for row in s.iter() {
            out.extend(reciprocal_rank(row, self.k));
        }
        Batch::new(self.num_classes, out)
    }
}
