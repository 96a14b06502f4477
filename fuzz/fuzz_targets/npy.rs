//! NumPy `.npy` (`<f4`): an error names the file; an array that reads writes back bit for bit.
#![no_main]

use flowloop::formats::{read_npy_f32, write_npy_f32};
use flowloop_fuzz::{assert_names, file};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let path = file("in.npy", data);
    match read_npy_f32(&path) {
        Ok((shape, values)) => {
            assert_eq!(shape.iter().product::<usize>(), values.len());
            let out = path.with_file_name("out.npy");
            write_npy_f32(&out, &shape, &values).expect("write what was read");
            let (s2, v2) = read_npy_f32(&out).expect("read what was written");
            assert_eq!(s2, shape);
            assert!(
                v2.iter()
                    .zip(&values)
                    .all(|(a, b)| a.to_bits() == b.to_bits())
            );
        }
        Err(e) => assert_names(&e, &path),
    }
});
