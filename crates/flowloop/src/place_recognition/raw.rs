//! The raw-pixel baseline descriptor: the image downsampled to a thumbnail, normalised to zero
//! mean and unit L2 norm (so cosine similarity is the normalised cross-correlation of the two
//! thumbnails).

use super::{Describer, PlaceError};
use crate::input::{FrameImage, FrameIndex};

/// Thumbnail descriptor (the `raw` model of `flowloop vpr-eval`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct RawDescriptor {
    /// Thumbnail width, pixels.
    pub width: u32,
    /// Thumbnail height, pixels.
    pub height: u32,
}

impl Default for RawDescriptor {
    /// 64 x 32, the resolution of the Nordland fixture.
    fn default() -> Self {
        Self {
            width: 64,
            height: 32,
        }
    }
}

/// Gray thumbnail of `image` at `width x height` (area-weighted triangle filter), values in
/// `[0, 1]`, row-major.
pub fn thumbnail(image: &FrameImage, width: u32, height: u32) -> Vec<f32> {
    let gray = image.to_gray();
    let small = if gray.width() == width && gray.height() == height {
        gray
    } else {
        image::imageops::resize(&gray, width, height, image::imageops::FilterType::Triangle)
    };
    small
        .as_raw()
        .iter()
        .map(|&v| f32::from(v) / 255.0)
        .collect()
}

impl Describer for RawDescriptor {
    fn name(&self) -> &str {
        "raw"
    }

    fn dim(&self) -> usize {
        (self.width * self.height) as usize
    }

    fn describe(&self, image: &FrameImage) -> Result<Vec<f32>, PlaceError> {
        if image.width() == 0 || image.height() == 0 || self.width == 0 || self.height == 0 {
            return Err(PlaceError::BadFrame {
                index: FrameIndex(0),
                message: "empty image or thumbnail size".into(),
            });
        }
        let mut v = thumbnail(image, self.width, self.height);
        let mean = v.iter().sum::<f32>() / v.len() as f32;
        v.iter_mut().for_each(|x| *x -= mean);
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        if n > 1e-6 {
            v.iter_mut().for_each(|x| *x /= n);
        } else {
            // A uniform image: any unit vector is as good; use the constant direction so the
            // descriptor stays valid.
            let c = 1.0 / (v.len() as f32).sqrt();
            v.iter_mut().for_each(|x| *x = c);
        }
        Ok(v)
    }
}
