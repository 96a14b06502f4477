//! One camera frame.

use super::{FrameIndex, InputError, Result};
use flowloop_geometry::{PinholeIntrinsics, Se3};
use std::path::Path;

/// Pixels of a frame: 8-bit gray or 8-bit RGB.
#[derive(Clone, Debug, PartialEq)]
pub enum FrameImage {
    /// 8-bit grayscale.
    Gray(image::GrayImage),
    /// 8-bit RGB.
    Rgb(image::RgbImage),
}

impl FrameImage {
    /// Decodes an image file; 16-bit and alpha images are converted to 8-bit gray or RGB.
    ///
    /// # Errors
    /// [`InputError::Image`] naming the file if it is missing, corrupt, truncated or empty (zero
    /// width or height).
    pub fn open(path: &Path) -> Result<Self> {
        let img = image::ImageReader::open(path)
            .map_err(|e| InputError::Image {
                path: path.to_path_buf(),
                message: e.to_string(),
            })?
            .with_guessed_format()
            .map_err(|e| InputError::Image {
                path: path.to_path_buf(),
                message: e.to_string(),
            })?
            .decode()
            .map_err(|e| InputError::Image {
                path: path.to_path_buf(),
                message: e.to_string(),
            })?;
        if img.width() == 0 || img.height() == 0 {
            return Err(InputError::Image {
                path: path.to_path_buf(),
                message: format!("image is empty ({}x{} pixels)", img.width(), img.height()),
            });
        }
        Ok(Self::from_dynamic(img))
    }

    /// From a decoded image of any pixel type.
    pub fn from_dynamic(img: image::DynamicImage) -> Self {
        use image::DynamicImage as D;
        match img {
            D::ImageLuma8(g) => Self::Gray(g),
            D::ImageLuma16(_) | D::ImageLumaA8(_) | D::ImageLumaA16(_) => {
                Self::Gray(img.to_luma8())
            }
            D::ImageRgb8(c) => Self::Rgb(c),
            other => Self::Rgb(other.to_rgb8()),
        }
    }

    /// Width in pixels.
    pub fn width(&self) -> u32 {
        match self {
            Self::Gray(g) => g.width(),
            Self::Rgb(c) => c.width(),
        }
    }

    /// Height in pixels.
    pub fn height(&self) -> u32 {
        match self {
            Self::Gray(g) => g.height(),
            Self::Rgb(c) => c.height(),
        }
    }

    /// True for a colour image.
    pub fn is_rgb(&self) -> bool {
        matches!(self, Self::Rgb(_))
    }

    /// A grayscale copy (ITU-R 601 luma for colour images).
    pub fn to_gray(&self) -> image::GrayImage {
        match self {
            Self::Gray(g) => g.clone(),
            Self::Rgb(c) => image::DynamicImage::ImageRgb8(c.clone()).to_luma8(),
        }
    }

    /// An RGB copy (gray replicated into three channels).
    pub fn to_rgb(&self) -> image::RgbImage {
        match self {
            Self::Gray(g) => image::DynamicImage::ImageLuma8(g.clone()).to_rgb8(),
            Self::Rgb(c) => c.clone(),
        }
    }
}

/// A camera frame as delivered by a [`FrameSource`](super::FrameSource).
#[derive(Clone, Debug)]
pub struct Frame {
    /// Position in its sequence.
    pub index: FrameIndex,
    /// Time in seconds.
    pub timestamp: f64,
    /// The pixels.
    pub image: FrameImage,
    /// Intrinsics at the resolution of `image`.
    pub intrinsics: PinholeIntrinsics,
    /// Ground-truth `world_from_cam`, when the dataset provides it.
    pub world_from_cam: Option<Se3>,
}

impl Frame {
    /// A frame pushed through the API (a camera callback, a decoded video): `image` (an
    /// [`image::GrayImage`], an [`image::RgbImage`] or a [`FrameImage`]) taken at `timestamp`
    /// seconds by a camera with `intrinsics`, without ground truth.
    ///
    /// ```
    /// use flowloop_geometry::PinholeIntrinsics;
    /// use flowloop_io::input::Frame;
    ///
    /// let k = PinholeIntrinsics::new(500.0, 500.0, 320.0, 240.0, 640, 480)?;
    /// let frame = Frame::new(0, 0.0, image::GrayImage::new(640, 480), k)?;
    /// assert_eq!(frame.image.width(), 640);
    /// // An image of another size than the intrinsics is refused.
    /// assert!(Frame::new(1, 0.1, image::GrayImage::new(320, 240), k).is_err());
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    ///
    /// # Errors
    /// [`InputError::Frame`] if the image is empty, its size is not `intrinsics`' size, or
    /// `timestamp` is not finite.
    pub fn new(
        index: impl Into<FrameIndex>,
        timestamp: f64,
        image: impl Into<FrameImage>,
        intrinsics: PinholeIntrinsics,
    ) -> Result<Self> {
        let (index, image) = (index.into(), image.into());
        let err = |message: String| InputError::Frame { index, message };
        let (w, h) = (image.width(), image.height());
        if w == 0 || h == 0 {
            return Err(err(format!("image is empty ({w}x{h} pixels)")));
        }
        if (w, h) != (intrinsics.width, intrinsics.height) {
            return Err(err(format!(
                "image is {w}x{h}, but the intrinsics are for {}x{}",
                intrinsics.width, intrinsics.height
            )));
        }
        if !timestamp.is_finite() {
            return Err(err(format!("time stamp {timestamp} is not finite")));
        }
        Ok(Self {
            index,
            timestamp,
            image,
            intrinsics,
            world_from_cam: None,
        })
    }

    /// This frame with the ground-truth pose `world_from_cam` (for evaluation).
    #[must_use]
    pub fn with_ground_truth(mut self, world_from_cam: Se3) -> Self {
        self.world_from_cam = Some(world_from_cam);
        self
    }
}

impl From<image::GrayImage> for FrameImage {
    fn from(img: image::GrayImage) -> Self {
        Self::Gray(img)
    }
}

impl From<image::RgbImage> for FrameImage {
    fn from(img: image::RgbImage) -> Self {
        Self::Rgb(img)
    }
}

#[cfg(test)]
mod fuzz_regressions {
    #![allow(clippy::unwrap_used)]
    use super::*;

    /// `fuzz/run.sh` (target `frame_image`): a PBM header with width 0 decoded to an empty image,
    /// and the image folder blamed its calibration file ("image size must be positive").
    #[test]
    fn an_empty_image_is_an_error_naming_the_image() {
        let dir = tempfile::tempdir().unwrap();
        let frames = dir.path().join("frames");
        std::fs::create_dir_all(&frames).unwrap();
        let img = frames.join("000000.pgm");
        let mut bytes = b"P4 ".to_vec();
        bytes.extend(std::iter::repeat_n(b'0', 50));
        bytes.extend_from_slice(b" 4 \x12 5");
        std::fs::write(&img, &bytes).unwrap();
        let e = FrameImage::open(&img).unwrap_err().to_string();
        assert!(
            e.contains("000000.pgm") && e.contains("empty (0x4 pixels)"),
            "{e}"
        );
        let calib = dir.path().join("calib.txt");
        std::fs::write(&calib, "100 100 32 24\n").unwrap();
        let e = crate::input::ImageFolder::open(&frames, &calib, None)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("000000.pgm") && e.contains("empty"), "{e}");
    }
}
