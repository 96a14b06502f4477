//! ROS 2 messages that flowloop reads from and writes to bags, CDR-decoded and -encoded by hand
//! on [`CdrReader`] / [`CdrWriter`], with their `ros2msg` schema texts.
//!
//! Field order and types follow the ROS 2 Jazzy `.msg` definitions (`sensor_msgs`,
//! `geometry_msgs`, `nav_msgs`, `std_msgs`, `builtin_interfaces`); a message is its fields in
//! order with the CDR alignment rules of [`super::cdr`]. Decoders stop after the fields they
//! need (trailing fields are not checked), and borrow large byte arrays from the message.
//!
//! Poses are `parent_from_child`: a `geometry_msgs/msg/PoseStamped` with `header.frame_id =
//! "world"` is `world_from_body` with the quaternion in ROS order `(x, y, z, w)`.
//!
//! The custom `flowloop_msgs/msg/LoopClosure` message ([`LoopClosure`], schema
//! [`LOOP_CLOSURE_MSGDEF`]) carries one accepted loop closure.

use super::cdr::{CdrError, CdrReader, CdrWriter};
use super::poses::QUATERNION_TOLERANCE;
use flowloop_geometry::{Quat, Se3, Vec3, na};

/// `builtin_interfaces/msg/Time`: seconds and nanoseconds since the epoch (or since start).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord)]
pub struct Time {
    /// Whole seconds.
    pub sec: i32,
    /// Nanoseconds, `0..1e9`.
    pub nanosec: u32,
}

impl Time {
    /// Seconds as `f64`.
    pub fn to_seconds(&self) -> f64 {
        f64::from(self.sec) + f64::from(self.nanosec) * 1e-9
    }

    /// Nanoseconds as `i64`.
    pub fn to_nanos(&self) -> i64 {
        i64::from(self.sec) * 1_000_000_000 + i64::from(self.nanosec)
    }

    /// From nanoseconds; `None` outside the `int32` seconds range.
    pub fn from_nanos(ns: i64) -> Option<Self> {
        let sec = i32::try_from(ns.div_euclid(1_000_000_000)).ok()?;
        let nanosec = u32::try_from(ns.rem_euclid(1_000_000_000)).ok()?;
        Some(Self { sec, nanosec })
    }

    /// From seconds, rounded to the nearest nanosecond. The fraction is split off before scaling,
    /// so epoch-scale stamps keep all the precision `f64` has. `None` for non-finite values or
    /// values outside the `int32` seconds range.
    pub fn from_seconds(t: f64) -> Option<Self> {
        if !t.is_finite() {
            return None;
        }
        let whole = t.floor();
        let mut ns = ((t - whole) * 1e9).round() as i64;
        let mut sec = whole as i64;
        if ns >= 1_000_000_000 {
            sec += 1;
            ns -= 1_000_000_000;
        }
        Self::from_nanos(sec.checked_mul(1_000_000_000)?.checked_add(ns)?)
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            sec: r.i32()?,
            nanosec: r.u32()?,
        })
    }

    fn write(&self, w: &mut CdrWriter) {
        w.i32(self.sec).u32(self.nanosec);
    }
}

/// `std_msgs/msg/Header`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Header {
    /// Acquisition time.
    pub stamp: Time,
    /// Coordinate frame.
    pub frame_id: String,
}

impl Header {
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        let stamp = Time::read(r)?;
        Ok(Self {
            stamp,
            frame_id: r.string()?.to_owned(),
        })
    }

    fn write(&self, w: &mut CdrWriter) {
        self.stamp.write(w);
        w.string(&self.frame_id);
    }
}

/// `geometry_msgs/msg/Pose`: position and orientation quaternion `(x, y, z, w)`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Pose {
    /// `position.{x,y,z}`.
    pub position: [f64; 3],
    /// `orientation.{x,y,z,w}`.
    pub orientation: [f64; 4],
}

impl Pose {
    /// From a rigid transform.
    pub fn from_se3(t: &Se3) -> Self {
        let q = t.rotation.quaternion();
        Self {
            position: [t.translation.x, t.translation.y, t.translation.z],
            orientation: [q.i, q.j, q.k, q.w],
        }
    }

    /// To a rigid transform; the quaternion is normalised.
    ///
    /// # Errors
    /// A message if a value is not finite or `| |q| − 1 |` exceeds
    /// [`QUATERNION_TOLERANCE`].
    pub fn to_se3(&self) -> Result<Se3, String> {
        let [x, y, z, w] = self.orientation;
        if self
            .position
            .iter()
            .chain(self.orientation.iter())
            .any(|v| !v.is_finite())
        {
            return Err("non-finite value in pose".into());
        }
        let q = na::Quaternion::new(w, x, y, z);
        let n = q.norm();
        if (n - 1.0).abs() > QUATERNION_TOLERANCE {
            return Err(format!("orientation quaternion has norm {n}, not 1"));
        }
        let [px, py, pz] = self.position;
        Ok(Se3::new(Quat::from_quaternion(q), Vec3::new(px, py, pz)))
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            position: r.f64_array()?,
            orientation: r.f64_array()?,
        })
    }

    fn write(&self, w: &mut CdrWriter) {
        w.f64_array(&self.position).f64_array(&self.orientation);
    }
}

/// `sensor_msgs/msg/Image` (the pixel bytes are borrowed from the message).
#[derive(Clone, Debug, PartialEq)]
pub struct Image<'a> {
    /// Stamp and optical frame.
    pub header: Header,
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// Pixel encoding (`mono8`, `rgb8`, `bgr8`, ...).
    pub encoding: String,
    /// Byte order of multi-byte pixels.
    pub is_bigendian: bool,
    /// Row length in bytes.
    pub step: u32,
    /// Pixel data, `step * height` bytes.
    pub data: &'a [u8],
}

impl<'a> Image<'a> {
    /// Decodes a CDR message.
    ///
    /// # Errors
    /// [`CdrError`] with the byte offset.
    pub fn decode(msg: &'a [u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(msg)?;
        Ok(Self {
            header: Header::read(&mut r)?,
            height: r.u32()?,
            width: r.u32()?,
            encoding: r.string()?.to_owned(),
            is_bigendian: r.u8()? != 0,
            step: r.u32()?,
            data: r.bytes()?,
        })
    }

    /// Encodes as little-endian CDR.
    pub fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::default();
        self.header.write(&mut w);
        w.u32(self.height)
            .u32(self.width)
            .string(&self.encoding)
            .u8(u8::from(self.is_bigendian))
            .u32(self.step)
            .bytes(self.data);
        w.finish()
    }
}

/// `sensor_msgs/msg/CompressedImage` (the bytes are borrowed from the message).
#[derive(Clone, Debug, PartialEq)]
pub struct CompressedImage<'a> {
    /// Stamp and optical frame.
    pub header: Header,
    /// `png`, `jpeg`, or image_transport's `"<encoding>; <codec> compressed <encoding>"`.
    pub format: String,
    /// The compressed file bytes.
    pub data: &'a [u8],
}

impl<'a> CompressedImage<'a> {
    /// Decodes a CDR message.
    ///
    /// # Errors
    /// [`CdrError`] with the byte offset.
    pub fn decode(msg: &'a [u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(msg)?;
        Ok(Self {
            header: Header::read(&mut r)?,
            format: r.string()?.to_owned(),
            data: r.bytes()?,
        })
    }

    /// Encodes as little-endian CDR.
    pub fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::default();
        self.header.write(&mut w);
        w.string(&self.format).bytes(self.data);
        w.finish()
    }
}

/// `sensor_msgs/msg/RegionOfInterest`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RegionOfInterest {
    /// Leftmost pixel.
    pub x_offset: u32,
    /// Topmost pixel.
    pub y_offset: u32,
    /// Rows (0 = full image).
    pub height: u32,
    /// Columns (0 = full image).
    pub width: u32,
    /// Whether the ROI should be rectified.
    pub do_rectify: bool,
}

/// `sensor_msgs/msg/CameraInfo`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CameraInfo {
    /// Stamp and optical frame.
    pub header: Header,
    /// Calibrated image rows.
    pub height: u32,
    /// Calibrated image columns.
    pub width: u32,
    /// `plumb_bob`, `rational_polynomial`, `equidistant`, ...
    pub distortion_model: String,
    /// Distortion coefficients (`k1 k2 t1 t2 k3` for `plumb_bob`).
    pub d: Vec<f64>,
    /// Row-major 3x3 intrinsics of the raw image.
    pub k: [f64; 9],
    /// Row-major 3x3 rectification rotation.
    pub r: [f64; 9],
    /// Row-major 3x4 projection of the rectified image.
    pub p: [f64; 12],
    /// Horizontal binning (0 or 1 = none).
    pub binning_x: u32,
    /// Vertical binning (0 or 1 = none).
    pub binning_y: u32,
    /// Region of interest.
    pub roi: RegionOfInterest,
}

impl CameraInfo {
    /// Decodes a CDR message.
    ///
    /// # Errors
    /// [`CdrError`] with the byte offset.
    pub fn decode(msg: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(msg)?;
        Ok(Self {
            header: Header::read(&mut r)?,
            height: r.u32()?,
            width: r.u32()?,
            distortion_model: r.string()?.to_owned(),
            d: r.f64_sequence()?,
            k: r.f64_array()?,
            r: r.f64_array()?,
            p: r.f64_array()?,
            binning_x: r.u32()?,
            binning_y: r.u32()?,
            roi: RegionOfInterest {
                x_offset: r.u32()?,
                y_offset: r.u32()?,
                height: r.u32()?,
                width: r.u32()?,
                do_rectify: r.bool()?,
            },
        })
    }

    /// Encodes as little-endian CDR.
    pub fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::default();
        self.header.write(&mut w);
        w.u32(self.height)
            .u32(self.width)
            .string(&self.distortion_model)
            .f64_sequence(&self.d)
            .f64_array(&self.k)
            .f64_array(&self.r)
            .f64_array(&self.p)
            .u32(self.binning_x)
            .u32(self.binning_y)
            .u32(self.roi.x_offset)
            .u32(self.roi.y_offset)
            .u32(self.roi.height)
            .u32(self.roi.width)
            .bool(self.roi.do_rectify);
        w.finish()
    }
}

/// `geometry_msgs/msg/PoseStamped`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PoseStamped {
    /// Stamp and parent frame.
    pub header: Header,
    /// `parent_from_body`.
    pub pose: Pose,
}

impl PoseStamped {
    /// Decodes a CDR message.
    ///
    /// # Errors
    /// [`CdrError`] with the byte offset.
    pub fn decode(msg: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(msg)?;
        Self::read(&mut r)
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            header: Header::read(r)?,
            pose: Pose::read(r)?,
        })
    }

    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        self.pose.write(w);
    }

    /// Encodes as little-endian CDR.
    pub fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::default();
        self.write(&mut w);
        w.finish()
    }
}

/// Decodes the pose of a `geometry_msgs/msg/PoseWithCovarianceStamped` (the covariance is not
/// read).
///
/// # Errors
/// [`CdrError`] with the byte offset.
pub fn decode_pose_with_covariance_stamped(msg: &[u8]) -> Result<PoseStamped, CdrError> {
    let mut r = CdrReader::new(msg)?;
    PoseStamped::read(&mut r)
}

/// Decodes the header and pose of a `nav_msgs/msg/Odometry` (`header.frame_id` is the parent,
/// the child frame, covariance and twist are not returned).
///
/// # Errors
/// [`CdrError`] with the byte offset.
pub fn decode_odometry(msg: &[u8]) -> Result<PoseStamped, CdrError> {
    let mut r = CdrReader::new(msg)?;
    let header = Header::read(&mut r)?;
    let _child_frame_id = r.string()?;
    Ok(PoseStamped {
        header,
        pose: Pose::read(&mut r)?,
    })
}

/// `nav_msgs/msg/Path`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Path {
    /// Stamp and frame of the path.
    pub header: Header,
    /// The poses in order.
    pub poses: Vec<PoseStamped>,
}

impl Path {
    /// Decodes a CDR message.
    ///
    /// # Errors
    /// [`CdrError`] with the byte offset.
    pub fn decode(msg: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(msg)?;
        let header = Header::read(&mut r)?;
        // A PoseStamped takes at least 4 + 4 + 4 + 56 bytes.
        let n = r.sequence_len(68, "geometry_msgs/PoseStamped[]")?;
        let poses = (0..n)
            .map(|_| PoseStamped::read(&mut r))
            .collect::<Result<_, _>>()?;
        Ok(Self { header, poses })
    }

    /// Encodes as little-endian CDR.
    pub fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::default();
        self.header.write(&mut w);
        w.len(self.poses.len());
        for p in &self.poses {
            p.write(&mut w);
        }
        w.finish()
    }
}

/// `flowloop_msgs/msg/LoopClosure`: one loop closure accepted into the pose graph. See
/// [`LOOP_CLOSURE_MSGDEF`] for the field meanings.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LoopClosure {
    /// `stamp` = time of the query frame, `frame_id` = the world frame.
    pub header: Header,
    /// Frame index of the query (newer) keyframe.
    pub query_frame: u32,
    /// Frame index of the matched (older) keyframe.
    pub match_frame: u32,
    /// Time of the matched keyframe.
    pub match_stamp: Time,
    /// Rotation and translation of the measured `match_from_query` edge.
    pub match_from_query: Pose,
    /// Scale of the Sim(3) edge (1 for an SE(3) edge).
    pub scale: f64,
    /// Place-recognition similarity of the match.
    pub score: f64,
    /// Geometric inliers that verified the match.
    pub inliers: u32,
    /// World position of the query camera (corrected), for drawing.
    pub query_position: [f64; 3],
    /// World position of the matched camera (corrected), for drawing.
    pub match_position: [f64; 3],
}

impl LoopClosure {
    /// Decodes a CDR message.
    ///
    /// # Errors
    /// [`CdrError`] with the byte offset.
    pub fn decode(msg: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(msg)?;
        Ok(Self {
            header: Header::read(&mut r)?,
            query_frame: r.u32()?,
            match_frame: r.u32()?,
            match_stamp: Time::read(&mut r)?,
            match_from_query: Pose::read(&mut r)?,
            scale: r.f64()?,
            score: r.f64()?,
            inliers: r.u32()?,
            query_position: r.f64_array()?,
            match_position: r.f64_array()?,
        })
    }

    /// Encodes as little-endian CDR.
    pub fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::default();
        self.header.write(&mut w);
        w.u32(self.query_frame).u32(self.match_frame);
        self.match_stamp.write(&mut w);
        self.match_from_query.write(&mut w);
        w.f64(self.scale)
            .f64(self.score)
            .u32(self.inliers)
            .f64_array(&self.query_position)
            .f64_array(&self.match_position);
        w.finish()
    }
}

const SEPARATOR: &str =
    "================================================================================\n";

const HEADER_DEF: &str = "\
# Standard metadata for higher-level stamped data types.
builtin_interfaces/Time stamp
string frame_id
";

const TIME_DEF: &str = "\
int32 sec
uint32 nanosec
";

const POSE_DEF: &str = "\
# A representation of pose in free space, composed of position and orientation.
Point position
Quaternion orientation
";

const POINT_DEF: &str = "\
float64 x
float64 y
float64 z
";

const QUATERNION_DEF: &str = "\
float64 x 0
float64 y 0
float64 z 0
float64 w 1
";

fn dependencies(out: &mut String, deps: &[(&str, &str)]) {
    for (name, text) in deps {
        out.push_str(SEPARATOR);
        out.push_str("MSG: ");
        out.push_str(name);
        out.push('\n');
        out.push_str(text);
    }
}

fn pose_stamped_deps() -> [(&'static str, &'static str); 5] {
    [
        ("std_msgs/Header", HEADER_DEF),
        ("builtin_interfaces/Time", TIME_DEF),
        ("geometry_msgs/Pose", POSE_DEF),
        ("geometry_msgs/Point", POINT_DEF),
        ("geometry_msgs/Quaternion", QUATERNION_DEF),
    ]
}

/// Schema name of [`PoseStamped`].
pub const POSE_STAMPED_NAME: &str = "geometry_msgs/msg/PoseStamped";
/// Schema name of [`Path`].
pub const PATH_NAME: &str = "nav_msgs/msg/Path";
/// Schema name of [`LoopClosure`].
pub const LOOP_CLOSURE_NAME: &str = "flowloop_msgs/msg/LoopClosure";

/// `ros2msg` schema text of `geometry_msgs/msg/PoseStamped` with its dependencies, in the
/// rosbag2 layout (the message, then `MSG: pkg/Type` blocks after separator lines).
pub fn pose_stamped_msgdef() -> String {
    let mut s = String::from(
        "# A Pose with reference coordinate frame and timestamp\nstd_msgs/Header header\nPose pose\n",
    );
    dependencies(&mut s, &pose_stamped_deps());
    s
}

/// `ros2msg` schema text of `nav_msgs/msg/Path` with its dependencies.
pub fn path_msgdef() -> String {
    let mut s = String::from(
        "# An array of poses that represents a Path for a robot to follow.\nstd_msgs/Header header\ngeometry_msgs/PoseStamped[] poses\n",
    );
    let mut deps = vec![(
        "geometry_msgs/PoseStamped",
        "std_msgs/Header header\nPose pose\n",
    )];
    deps.extend(pose_stamped_deps());
    dependencies(&mut s, &deps);
    s
}

/// Message text of `flowloop_msgs/msg/LoopClosure` (without dependencies).
pub const LOOP_CLOSURE_MSGDEF: &str = "\
# A loop closure accepted by flowloop's pose graph.
# header.stamp is the time of the query frame, header.frame_id the world frame.
std_msgs/Header header
# Frame indices (0-based, in input order) of the query (newer) and matched (older) keyframes.
uint32 query_frame
uint32 match_frame
# Time of the matched keyframe.
builtin_interfaces/Time match_stamp
# The measured relative pose match_from_query (rotation and translation of the Sim(3) edge).
geometry_msgs/Pose match_from_query
# Scale of the Sim(3) edge (1 for an SE(3) edge).
float64 scale
# Place-recognition similarity of the match and the number of geometric inliers.
float64 score
uint32 inliers
# World positions of the two cameras after the correction, for drawing the loop.
geometry_msgs/Point query_position
geometry_msgs/Point match_position
";

/// `ros2msg` schema text of `flowloop_msgs/msg/LoopClosure` with its dependencies.
pub fn loop_closure_msgdef() -> String {
    let mut s = String::from(LOOP_CLOSURE_MSGDEF);
    dependencies(&mut s, &pose_stamped_deps());
    s
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn pose_stamped_bytes_by_hand() {
        // header.stamp = (5, 7), frame_id = "w", position (1, 2, 3), orientation (0, 0, 0, 1).
        let mut expected = vec![0x00, 0x01, 0x00, 0x00]; // CDR_LE
        expected.extend_from_slice(&5i32.to_le_bytes()); // byte 4
        expected.extend_from_slice(&7u32.to_le_bytes()); // byte 8
        expected.extend_from_slice(&2u32.to_le_bytes()); // byte 12: "w" + NUL
        expected.extend_from_slice(b"w\0"); // bytes 16..18
        expected.extend_from_slice(&[0; 2]); // pad: float64 at 8k after the header -> byte 20
        for v in [1.0f64, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0] {
            expected.extend_from_slice(&v.to_le_bytes());
        }
        let msg = PoseStamped {
            header: Header {
                stamp: Time { sec: 5, nanosec: 7 },
                frame_id: "w".into(),
            },
            pose: Pose {
                position: [1.0, 2.0, 3.0],
                orientation: [0.0, 0.0, 0.0, 1.0],
            },
        };
        assert_eq!(msg.encode(), expected);
        assert_eq!(PoseStamped::decode(&expected).unwrap(), msg);
    }

    #[test]
    fn big_endian_image_decodes() {
        // Image { header (0, 0, ""), height 1, width 2, "mono8", is_bigendian 1, step 2, [3, 4] }
        let mut m = vec![0x00, 0x00, 0x00, 0x00]; // CDR_BE
        m.extend_from_slice(&[0, 0, 0, 0, 0, 0, 0, 0]); // stamp
        m.extend_from_slice(&[0, 0, 0, 1, 0]); // frame_id "" (len 1 + NUL), ends at byte 17
        m.extend_from_slice(&[0, 0, 0]); // pad to byte 20
        m.extend_from_slice(&[0, 0, 0, 1, 0, 0, 0, 2]); // height, width
        m.extend_from_slice(&[0, 0, 0, 6]);
        m.extend_from_slice(b"mono8\0"); // bytes 32..38
        m.push(1); // is_bigendian at byte 38
        m.push(0); // pad to byte 40
        m.extend_from_slice(&[0, 0, 0, 2]); // step
        m.extend_from_slice(&[0, 0, 0, 2, 3, 4]); // data
        let img = Image::decode(&m).unwrap();
        assert_eq!((img.height, img.width, img.step), (1, 2, 2));
        assert_eq!(img.encoding, "mono8");
        assert!(img.is_bigendian);
        assert_eq!(img.data, &[3, 4]);
    }

    #[test]
    fn camera_info_path_and_loop_round_trip() {
        let info = CameraInfo {
            header: Header {
                stamp: Time { sec: 1, nanosec: 2 },
                frame_id: "camera".into(),
            },
            height: 376,
            width: 1241,
            distortion_model: "plumb_bob".into(),
            d: vec![0.1, -0.2, 0.0, 0.0, 0.01],
            k: [
                718.856, 0.0, 607.1928, 0.0, 718.856, 185.2157, 0.0, 0.0, 1.0,
            ],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [0.5; 12],
            binning_x: 0,
            binning_y: 2,
            roi: RegionOfInterest {
                x_offset: 1,
                y_offset: 2,
                height: 3,
                width: 4,
                do_rectify: true,
            },
        };
        assert_eq!(CameraInfo::decode(&info.encode()).unwrap(), info);
        let p = PoseStamped {
            header: Header {
                stamp: Time { sec: 3, nanosec: 4 },
                frame_id: "world".into(),
            },
            pose: Pose::from_se3(&Se3::exp(&flowloop_geometry::Vec6::new(
                0.1, 0.2, 0.3, 0.4, 0.5, 0.6,
            ))),
        };
        let path = Path {
            header: p.header.clone(),
            poses: vec![p.clone(), p.clone(), p],
        };
        assert_eq!(Path::decode(&path.encode()).unwrap(), path);
        let lc = LoopClosure {
            header: path.header.clone(),
            query_frame: 250,
            match_frame: 3,
            match_stamp: Time { sec: 0, nanosec: 9 },
            match_from_query: path.poses[0].pose,
            scale: 1.25,
            score: 0.875,
            inliers: 77,
            query_position: [1.0, 2.0, 3.0],
            match_position: [4.0, 5.0, 6.0],
        };
        assert_eq!(LoopClosure::decode(&lc.encode()).unwrap(), lc);
        // Truncated: the error names a byte offset inside the message.
        let bytes = lc.encode();
        let e = LoopClosure::decode(&bytes[..bytes.len() - 3]).unwrap_err();
        assert!(e.to_string().contains("at byte"), "{e}");
    }

    #[test]
    fn time_conversions() {
        let t = Time::from_seconds(1.5).unwrap();
        assert_eq!(
            t,
            Time {
                sec: 1,
                nanosec: 500_000_000
            }
        );
        assert_eq!(
            Time::from_seconds(-0.25).unwrap(),
            Time {
                sec: -1,
                nanosec: 750_000_000
            }
        );
        let e = Time::from_seconds(1_778_234_353.382_747).unwrap();
        assert_eq!(e.sec, 1_778_234_353);
        assert!((i64::from(e.nanosec) - 382_747_000).abs() < 300, "{e:?}");
        assert_eq!(
            Time::from_seconds(0.999_999_999_9).unwrap(),
            Time { sec: 1, nanosec: 0 }
        );
        assert!(Time::from_seconds(f64::NAN).is_none());
        assert!(Time::from_seconds(1e10).is_none());
        assert!((Time::from_nanos(3_006_768_000).unwrap().to_seconds() - 3.006768).abs() < 1e-12);
    }

    #[test]
    fn pose_quaternion_is_checked() {
        let p = Pose {
            position: [0.0; 3],
            orientation: [0.0, 0.0, 0.0, 2.0],
        };
        assert!(p.to_se3().unwrap_err().contains("norm"));
        let q = Pose {
            position: [1.0, 2.0, 3.0],
            orientation: [0.0, 0.0, (0.5f64).sin(), (0.5f64).cos()],
        };
        let t = q.to_se3().unwrap();
        assert!((t.angle() - 1.0).abs() < 1e-12);
        let back = Pose::from_se3(&t);
        assert_eq!(back.position, q.position);
        for (a, b) in back.orientation.iter().zip(q.orientation) {
            assert!((a - b).abs() < 1e-15);
        }
    }
}
