//! MCAP bags (record stream, chunk decompression, then CDR / Foxglove messages): opening and
//! reading every frame returns frames or errors with the file and byte offset, never a panic.
#![no_main]

use flowloop::input::McapSource;
use flowloop_fuzz::{assert_names, file};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let path = file("in.mcap", data);
    match McapSource::open(&path, None) {
        Ok(src) => {
            for f in src.take(64) {
                if let Err(e) = f {
                    assert_names(&e, &path);
                }
            }
        }
        Err(e) => assert_names(&e, &path),
    }
});
