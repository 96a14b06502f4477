//! Middlebury `.flo`: an error names the file; a field that reads writes back bit for bit.
#![no_main]

use flowloop::formats::{read_flo, write_flo};
use flowloop_fuzz::{assert_names, file};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let path = file("in.flo", data);
    match read_flo(&path) {
        Ok(f) => {
            assert_eq!(f.data.len(), 2 * f.width * f.height);
            let out = path.with_file_name("out.flo");
            write_flo(&out, &f).expect("write what was read");
            let back = read_flo(&out).expect("read what was written");
            assert_eq!((back.width, back.height), (f.width, f.height));
            assert!(
                back.data
                    .iter()
                    .zip(&f.data)
                    .all(|(a, b)| a.to_bits() == b.to_bits())
            );
        }
        Err(e) => assert_names(&e, &path),
    }
});
