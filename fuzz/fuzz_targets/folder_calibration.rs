//! The image-folder calibration file (`fx fy cx cy [k1 k2 p1 p2 [k3]]`): an error names the file
//! (and line); what reads is a valid camera.
#![no_main]

use flowloop::input::read_calibration_file;
use flowloop_fuzz::{assert_names, file};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let path = file("calib.txt", data);
    match read_calibration_file(&path, 640, 480) {
        Ok(k) => {
            assert!(k.fx > 0.0 && k.fy > 0.0 && k.fx.is_finite() && k.fy.is_finite());
            assert!(k.cx.is_finite() && k.cy.is_finite());
        }
        Err(e) => assert_names(&e, &path),
    }
});
