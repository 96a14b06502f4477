//! KITTI odometry folder: `calib.txt`, `times.txt` and `poses.txt`. The first byte picks the file
//! the rest of the input replaces; the other two stay valid. Opening must succeed or fail with an
//! error naming the file, and an opened sequence must deliver its frame.
#![no_main]

use flowloop::input::{FrameSource, KittiSequence};
use flowloop_fuzz::{assert_names, scratch};
use libfuzzer_sys::fuzz_target;
use std::sync::OnceLock;

const CALIB: &str = "P0: 7.18856e+02 0 6.071928e+02 0 0 7.18856e+02 1.852157e+02 0 0 0 1 0\n\
P1: 7.18856e+02 0 6.071928e+02 -3.861448e+02 0 7.18856e+02 1.852157e+02 0 0 0 1 0\n\
P2: 7.18856e+02 0 6.071928e+02 4.538225e+01 0 7.18856e+02 1.852157e+02 -1.130887e-01 0 0 1 3.779761e-03\n\
P3: 7.18856e+02 0 6.071928e+02 -3.372877e+02 0 7.18856e+02 1.852157e+02 2.369057e+00 0 0 1 4.915215e-03\n";
const TIMES: &str = "0.000000e+00\n1.036788e-01\n";
const POSES: &str = "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0.1 0 1 0 0 0 0 1 0.8\n";

fn folder() -> &'static std::path::Path {
    static DIR: OnceLock<std::path::PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = scratch().join("kitti");
        std::fs::create_dir_all(dir.join("image_0")).expect("mkdir");
        let img = image::GrayImage::from_fn(16, 8, |x, y| image::Luma([(x * 13 + y * 7) as u8]));
        for i in 0..2 {
            img.save(dir.join(format!("image_0/{i:06}.png")))
                .expect("png");
        }
        dir
    })
}

fuzz_target!(|data: &[u8]| {
    let Some((&which, body)) = data.split_first() else {
        return;
    };
    let dir = folder();
    let names = ["calib.txt", "times.txt", "poses.txt"];
    let valid = [CALIB, TIMES, POSES];
    let pick = usize::from(which % 3);
    for (i, name) in names.iter().enumerate() {
        let text = if i == pick { body } else { valid[i].as_bytes() };
        std::fs::write(dir.join(name), text).expect("write");
    }
    match KittiSequence::open(dir, 0) {
        Ok(seq) => {
            let k = seq.intrinsics();
            assert!(k.fx.is_finite() && k.fx > 0.0 && k.fy > 0.0, "{k:?}");
            for f in seq {
                let f = f.expect("a frame of an opened sequence");
                if let Some(p) = f.world_from_cam {
                    assert!(p.translation.iter().all(|v| v.is_finite()));
                }
            }
        }
        Err(e) => assert_names(&e, &dir.join(names[pick])),
    }
});
