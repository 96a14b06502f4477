//! EuRoC ground-truth csv: an error names the file (and line); what reads has finite poses.
#![no_main]

use flowloop::formats::read_euroc;
use flowloop_fuzz::{assert_names, file};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let path = file("data.csv", data);
    match read_euroc(&path) {
        Ok(t) => {
            for (s, p) in t.iter() {
                assert!(s.is_finite() && p.translation.iter().all(|v| v.is_finite()));
                assert!((p.rotation.norm() - 1.0).abs() < 1e-9);
            }
        }
        Err(e) => assert_names(&e, &path),
    }
});
