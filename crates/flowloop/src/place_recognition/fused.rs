//! Late fusion of describers: the weighted concatenation of unit descriptors, so that the cosine
//! of two fused descriptors is the weighted sum of the parts' cosines.
//!
//! For recognizers that fail on different images. On Nordland's held-out files the raw thumbnail
//! (it keeps the layout of the whole picture) and the distilled student (it keeps what survives
//! the snow) do: `vpr-eval --model student+raw`.

use super::{Describer, PlaceError};
use crate::input::FrameImage;

/// Describers with weights: the descriptor is `[sqrt(w_1) d_1, ..., sqrt(w_k) d_k]` for unit
/// descriptors `d_i` and weights summing to 1, itself a unit vector whose dot product with
/// another is `sum_i w_i cos_i`.
pub struct FusedDescriber {
    parts: Vec<(Box<dyn Describer>, f32)>,
    name: String,
}

impl FusedDescriber {
    /// Fuses `parts` with their weights (normalised to sum to 1). The name is the parts' names
    /// joined by `+`.
    ///
    /// # Errors
    /// [`PlaceError::Params`] with no part, or a weight that is negative or not finite, or
    /// weights summing to 0.
    pub fn new(parts: Vec<(Box<dyn Describer>, f32)>) -> Result<Self, PlaceError> {
        if parts.is_empty() {
            return Err(PlaceError::Params(
                "a fusion needs at least one part".into(),
            ));
        }
        if let Some((d, w)) = parts.iter().find(|(_, w)| !w.is_finite() || *w < 0.0) {
            return Err(PlaceError::Params(format!(
                "fusion weight {w} of '{}' is not a finite non-negative number",
                d.name()
            )));
        }
        let total: f32 = parts.iter().map(|(_, w)| w).sum();
        if total <= 0.0 {
            return Err(PlaceError::Params("fusion weights sum to 0".into()));
        }
        let name = parts
            .iter()
            .map(|(d, _)| d.name())
            .collect::<Vec<_>>()
            .join("+");
        Ok(Self {
            parts: parts.into_iter().map(|(d, w)| (d, w / total)).collect(),
            name,
        })
    }

    /// The parts' weights, summing to 1.
    pub fn weights(&self) -> Vec<f32> {
        self.parts.iter().map(|(_, w)| *w).collect()
    }

    fn fuse(&self, described: &[Vec<f32>]) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.dim());
        for ((_, w), d) in self.parts.iter().zip(described) {
            let norm = d.iter().map(|x| x * x).sum::<f32>().sqrt();
            let k = if norm > 0.0 { w.sqrt() / norm } else { 0.0 };
            out.extend(d.iter().map(|x| x * k));
        }
        out
    }
}

impl Describer for FusedDescriber {
    fn name(&self) -> &str {
        &self.name
    }

    fn dim(&self) -> usize {
        self.parts.iter().map(|(d, _)| d.dim()).sum()
    }

    fn describe(&self, image: &FrameImage) -> Result<Vec<f32>, PlaceError> {
        let described = self
            .parts
            .iter()
            .map(|(d, _)| d.describe(image))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(self.fuse(&described))
    }

    fn describe_batch(&self, images: &[FrameImage]) -> Result<Vec<Vec<f32>>, PlaceError> {
        let per_part = self
            .parts
            .iter()
            .map(|(d, _)| d.describe_batch(images))
            .collect::<Result<Vec<_>, _>>()?;
        Ok((0..images.len())
            .map(|i| {
                let described: Vec<Vec<f32>> = per_part.iter().map(|p| p[i].clone()).collect();
                self.fuse(&described)
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::place_recognition::{RawDescriptor, dot};

    fn image(k: u32) -> FrameImage {
        FrameImage::Gray(image::GrayImage::from_fn(32, 16, move |x, y| {
            image::Luma([((x * (k + 1) + y * (k + 2)) % 251) as u8])
        }))
    }

    #[test]
    fn the_fused_cosine_is_the_weighted_sum_of_the_parts() {
        let small = RawDescriptor {
            width: 8,
            height: 4,
        };
        let large = RawDescriptor {
            width: 32,
            height: 16,
        };
        let fused =
            FusedDescriber::new(vec![(Box::new(small), 3.0), (Box::new(large), 1.0)]).unwrap();
        assert_eq!(fused.dim(), 32 + 512);
        assert_eq!(fused.name(), "raw+raw");
        assert_eq!(fused.weights(), vec![0.75, 0.25]);
        let (a, b) = (image(1), image(5));
        let cos = |d: &dyn Describer| dot(&d.describe(&a).unwrap(), &d.describe(&b).unwrap());
        let want = 0.75 * cos(&small) + 0.25 * cos(&large);
        let fa = fused.describe(&a).unwrap();
        let fb = fused.describe_batch(&[image(5)]).unwrap().remove(0);
        assert!(
            (dot(&fa, &fb) - want).abs() < 1e-5,
            "{} vs {want}",
            dot(&fa, &fb)
        );
        assert!((dot(&fa, &fa) - 1.0).abs() < 1e-5);
    }

    #[test]
    fn bad_weights_are_refused() {
        let raw = || Box::new(RawDescriptor::default()) as Box<dyn Describer>;
        assert!(FusedDescriber::new(vec![]).is_err());
        assert!(FusedDescriber::new(vec![(raw(), -1.0)]).is_err());
        assert!(FusedDescriber::new(vec![(raw(), f32::NAN)]).is_err());
        assert!(FusedDescriber::new(vec![(raw(), 0.0)]).is_err());
    }
}
