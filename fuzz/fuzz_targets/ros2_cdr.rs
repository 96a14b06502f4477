//! CDR and the ROS 2 messages flowloop reads: `sensor_msgs/Image`, `CompressedImage`,
//! `CameraInfo`, `PoseStamped`, `Path`, `Odometry`, `PoseWithCovarianceStamped` and flowloop's
//! `LoopClosure`. The first byte picks the message; decoding returns a value or an error, never
//! panics or allocates beyond the message.
#![no_main]

use flowloop::formats::ros2;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&which, msg)) = data.split_first() else {
        return;
    };
    match which % 8 {
        0 => {
            if let Ok(img) = ros2::Image::decode(msg) {
                assert!(img.data.len() <= msg.len());
            }
        }
        1 => {
            if let Ok(img) = ros2::CompressedImage::decode(msg) {
                assert!(img.data.len() <= msg.len());
            }
        }
        2 => drop(ros2::CameraInfo::decode(msg)),
        3 => drop(ros2::PoseStamped::decode(msg)),
        4 => {
            if let Ok(p) = ros2::Path::decode(msg) {
                assert!(p.poses.len() <= msg.len());
            }
        }
        5 => drop(ros2::decode_odometry(msg)),
        6 => drop(ros2::decode_pose_with_covariance_stamped(msg)),
        _ => drop(ros2::LoopClosure::decode(msg)),
    }
});
