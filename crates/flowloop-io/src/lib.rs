//! flowloop's input and output formats.
//!
//! - [`formats`]: line-oriented text parsing with file and line errors, pose files (KITTI, TUM,
//!   TartanAir, EuRoC), Middlebury `.flo`, NumPy `.npy`, and the message encodings of MCAP bags
//!   (CDR, ROS 2, Foxglove).
//! - [`ids`]: [`ids::FrameIndex`] and [`ids::KeyframeId`], the numbers of frames and keyframes.
//! - [`input`]: frames and streaming frame sources (KITTI odometry, TartanAir, image folders, and
//!   MCAP bags behind the `mcap` feature).
//!
//! Every reader reports bad input as an error that names the file and the line or byte offset.
//!
//! # Features
//! - `mcap`: ROS 2 / Foxglove MCAP bags as a frame source ([`input::McapSource`]).

pub mod formats;
pub mod ids;
pub mod input;
