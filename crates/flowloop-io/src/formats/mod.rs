//! File formats shared by several stages: line-oriented text parsing with file/line errors,
//! pose files (KITTI, TUM, TartanAir, EuRoC csv), Middlebury `.flo` optical flow and NumPy `.npy` arrays,
//! and the message encodings found in MCAP bags: [`cdr`] (ROS 2 wire format), [`ros2`] (the ROS 2
//! messages flowloop reads and writes) and [`foxglove`] (Foxglove schemas in protobuf and JSON).
//!
//! Every reader reports the file and 1-based line (or byte offset) of the first problem it finds.

pub mod cdr;
mod flo;
pub mod foxglove;
mod npy;
mod poses;
pub mod ros2;
mod text;

pub use flo::{FlowField, UNKNOWN_FLOW_THRESHOLD, read_flo, write_flo};
pub use npy::{read_npy_f32, write_npy_f32};
pub use poses::{
    PoseFormat, QUATERNION_TOLERANCE, ROTATION_TOLERANCE, cam_from_ned, format_pose_line,
    ned_from_cam, pose_cam_from_ned, pose_ned_from_cam, read_euroc, read_kitti_matrices,
    read_kitti_poses, read_tartanair_poses, read_tum, write_kitti_poses, write_poses_atomic,
    write_tartanair_poses, write_tum,
};
pub use text::{FormatError, create_file, create_parent_dirs, data_lines, parse_floats};
