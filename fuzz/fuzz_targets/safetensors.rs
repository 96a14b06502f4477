//! Place-recognition weight files (safetensors with a `config` / `prefixes` metadata): loading
//! returns the networks or an error naming the file, never a panic (sizes from the metadata are
//! validated before any division or allocation).
#![no_main]

use flowloop::place_recognition::learned::load_networks;
use flowloop_fuzz::{assert_names, file};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let path = file("w.safetensors", data);
    if let Err(e) = load_networks(&path) {
        assert_names(&e, &path);
    }
});
