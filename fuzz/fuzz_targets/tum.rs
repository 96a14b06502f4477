//! TUM trajectory files: an error names the file (and line); what reads, writes and reads back to
//! the same stamps and positions.
#![no_main]

use flowloop::formats::{read_tum, write_tum};
use flowloop_fuzz::{assert_names, close, file};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let path = file("in.tum", data);
    match read_tum(&path) {
        Ok(t) => {
            let out = path.with_file_name("out.tum");
            write_tum(&out, &t).expect("write what was read");
            let back = read_tum(&out).expect("read what was written");
            assert_eq!(back.len(), t.len());
            for ((sa, a), (sb, b)) in t.iter().zip(back.iter()) {
                assert!(close(sa, sb, 1e-9), "{sa} vs {sb}");
                for k in 0..3 {
                    assert!(close(a.translation[k], b.translation[k], 1e-9));
                }
            }
        }
        Err(e) => assert_names(&e, &path),
    }
});
