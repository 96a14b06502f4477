//! Foxglove schemas in protobuf and JSON: `RawImage`, `CompressedImage`, `CameraCalibration`,
//! `PoseInFrame`. The first byte picks the schema and encoding; decoding returns a value or an
//! error (with the byte offset for protobuf), never panics.
#![no_main]

use flowloop::formats::foxglove::{CameraCalibration, CompressedImage, PoseInFrame, RawImage};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&which, msg)) = data.split_first() else {
        return;
    };
    let offset_named = |e: &dyn std::fmt::Display| {
        let m = e.to_string();
        assert!(!m.starts_with("protobuf") || m.contains("byte"), "{m}");
    };
    match which % 8 {
        0 => {
            if let Err(e) = RawImage::decode_protobuf(msg) {
                offset_named(&e);
            }
        }
        1 => drop(RawImage::decode_json(msg)),
        2 => {
            if let Err(e) = CompressedImage::decode_protobuf(msg) {
                offset_named(&e);
            }
        }
        3 => drop(CompressedImage::decode_json(msg)),
        4 => {
            if let Err(e) = CameraCalibration::decode_protobuf(msg) {
                offset_named(&e);
            }
        }
        5 => drop(CameraCalibration::decode_json(msg)),
        6 => {
            if let Err(e) = PoseInFrame::decode_protobuf(msg) {
                offset_named(&e);
            }
        }
        _ => drop(PoseInFrame::decode_json(msg)),
    }
});
