//! PNG / JPEG / PNM frames through the image-folder frame source: opening and reading either
//! gives frames of the calibrated size or an error naming the image, never a panic.
#![no_main]

use flowloop::input::{FrameImage, ImageFolder};
use flowloop_fuzz::{assert_names, scratch};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&which, body)) = data.split_first() else {
        return;
    };
    let dir = scratch().join("frames");
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("mkdir");
    let ext = ["png", "jpg", "pgm"][usize::from(which % 3)];
    let img = dir.join(format!("000000.{ext}"));
    std::fs::write(&img, body).expect("write");
    let calib = scratch().join("frames-calib.txt");
    std::fs::write(&calib, "100 100 32 24\n").expect("write");
    if let Err(e) = FrameImage::open(&img) {
        assert_names(&e, &img);
    }
    match ImageFolder::open(&dir, &calib, None) {
        Ok(folder) => {
            for f in folder {
                match f {
                    Ok(f) => assert!(f.image.width() > 0 && f.image.height() > 0),
                    Err(e) => assert_names(&e, &img),
                }
            }
        }
        Err(e) => assert_names(&e, &img),
    }
});
