//! TartanAir pose files (NED): an error names the file (and line); what reads, writes and reads
//! back to the same positions.
#![no_main]

use flowloop::formats::{read_tartanair_poses, write_tartanair_poses};
use flowloop_fuzz::{assert_names, close, file};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let path = file("pose_left.txt", data);
    match read_tartanair_poses(&path) {
        Ok(poses) => {
            let out = path.with_file_name("pose_out.txt");
            write_tartanair_poses(&out, &poses).expect("write what was read");
            let back = read_tartanair_poses(&out).expect("read what was written");
            assert_eq!(back.len(), poses.len());
            for (a, b) in poses.iter().zip(&back) {
                for k in 0..3 {
                    assert!(close(a.translation[k], b.translation[k], 1e-12));
                }
            }
        }
        Err(e) => assert_names(&e, &path),
    }
});
