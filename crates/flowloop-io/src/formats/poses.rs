//! Pose files: KITTI (12 floats), TUM (`t tx ty tz qx qy qz qw`), TartanAir (`tx ty tz qx qy qz qw`
//! in NED) and the EuRoC ground-truth csv (`t[ns], px, py, pz, qw, qx, qy, qz, ...`).
//!
//! # NED and the camera frame
//!
//! TartanAir stores poses in NED axes (x forward, y right, z down) for both the world and the
//! camera body. flowloop uses the camera optical frame (x right, y down, z forward) everywhere, so
//! a TartanAir pose `P_ned` becomes `P_cam = T · P_ned · T⁻¹` with
//! `T = cam_from_ned = [[0,1,0],[0,0,1],[1,0,0]]` (tartanair_tools `ned2cam`). This changes both the
//! world axes and the body axes, so a camera moving forward along NED x moves along camera z.

use super::text::{FormatError, data_lines, parse_floats};
use flowloop_geometry::{Mat3, Quat, Se3, Trajectory, Vec3, na};
use std::io::Write;
use std::path::Path;

/// Largest `|RᵀR − I|` (Frobenius) accepted in a KITTI pose line. Text files print 6–9 digits, so
/// honest files are far below it; a larger value means the matrix is not a rotation.
pub const ROTATION_TOLERANCE: f64 = 1e-3;
/// Largest `| |q| − 1 |` accepted for a quaternion in a pose line (it is then normalised).
pub const QUATERNION_TOLERANCE: f64 = 1e-3;

/// Pose-file formats.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PoseFormat {
    /// 12 floats per line: row-major 3x4 `world_from_cam`, no timestamps.
    Kitti,
    /// `timestamp tx ty tz qx qy qz qw`.
    Tum,
    /// `tx ty tz qx qy qz qw` in NED axes, no timestamps.
    TartanAir,
    /// EuRoC MAV `state_groundtruth_estimate0/data.csv`: `t[ns], px, py, pz, qw, qx, qy, qz`, then
    /// any number of further columns (velocity, biases), comma-separated.
    Euroc,
}

impl PoseFormat {
    /// True for formats whose lines carry a timestamp (TUM, EuRoC).
    pub fn has_timestamps(self) -> bool {
        matches!(self, Self::Tum | Self::Euroc)
    }

    /// The lowercase name used on the command line (`kitti`, `tum`, `tartanair`, `euroc`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Kitti => "kitti",
            Self::Tum => "tum",
            Self::TartanAir => "tartanair",
            Self::Euroc => "euroc",
        }
    }
}

impl std::str::FromStr for PoseFormat {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "kitti" => Ok(Self::Kitti),
            "tum" => Ok(Self::Tum),
            "tartanair" | "tartan" => Ok(Self::TartanAir),
            "euroc" => Ok(Self::Euroc),
            other => Err(format!(
                "unknown pose format '{other}' (kitti, tum, tartanair, euroc)"
            )),
        }
    }
}

/// `cam_from_ned`: the rotation taking NED axes (x forward, y right, z down) to camera axes
/// (x right, y down, z forward).
pub fn cam_from_ned() -> Mat3 {
    Mat3::new(0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0)
}

/// `ned_from_cam`, the inverse of [`cam_from_ned`].
pub fn ned_from_cam() -> Mat3 {
    cam_from_ned().transpose()
}

fn quat_from_xyzw(path: &Path, line: usize, v: &[f64]) -> Result<Quat, FormatError> {
    let q = na::Quaternion::new(v[3], v[0], v[1], v[2]);
    let n = q.norm();
    if (n - 1.0).abs() > QUATERNION_TOLERANCE {
        return Err(FormatError::line(
            path,
            line,
            format!("quaternion norm is {n:.6}, not 1"),
        ));
    }
    Ok(Quat::from_quaternion(q))
}

fn conjugate_axes(p: &Se3, a_from_b: &Mat3) -> Se3 {
    let r = a_from_b * p.rotation_matrix() * a_from_b.transpose();
    Se3::from_rotation_matrix(&r, a_from_b * p.translation)
}

/// A pose in NED axes converted to camera axes (see the module docs).
pub fn pose_cam_from_ned(p_ned: &Se3) -> Se3 {
    conjugate_axes(p_ned, &cam_from_ned())
}

/// A pose in camera axes converted to NED axes.
pub fn pose_ned_from_cam(p_cam: &Se3) -> Se3 {
    conjugate_axes(p_cam, &ned_from_cam())
}

/// Reads a KITTI pose file: one row-major 3x4 `world_from_cam` per line.
///
/// # Errors
/// The file and line of a ragged line, a non-number, a non-finite value or a matrix that is not
/// a rotation; an empty file.
pub fn read_kitti_poses(path: &Path) -> Result<Vec<Se3>, FormatError> {
    let rows = read_kitti_matrices(path)?;
    Ok(rows
        .iter()
        .map(|(_, m)| Se3::from_rotation_matrix(&rotation_of(m), Vec3::new(m[3], m[7], m[11])))
        .collect())
}

fn rotation_of(m: &[f64; 12]) -> Mat3 {
    Mat3::new(m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10])
}

/// Reads a KITTI pose file and returns every row-major 3x4 matrix exactly as written, with the
/// 1-based line it came from. The rotation block is checked as in [`read_kitti_poses`] (within
/// [`ROTATION_TOLERANCE`], determinant +1) but not re-orthonormalised, so tools that must agree
/// with evo (which uses the printed matrices as they are) can work on the raw values.
///
/// # Errors
/// The file and line of a ragged line, a non-number, a non-finite value or a matrix that is not
/// a rotation; an empty file.
pub fn read_kitti_matrices(path: &Path) -> Result<Vec<(usize, [f64; 12])>, FormatError> {
    let lines = data_lines(path)?;
    if lines.is_empty() {
        return Err(FormatError::file(path, "no poses in file"));
    }
    lines
        .iter()
        .map(|(n, l)| {
            let v = parse_floats(path, *n, l, Some(12))?;
            let mut m = [0.0; 12];
            m.copy_from_slice(&v);
            Se3::try_from_matrix3x4(&m, ROTATION_TOLERANCE)
                .map_err(|e| FormatError::line(path, *n, e))?;
            Ok((*n, m))
        })
        .collect()
}

/// Reads a EuRoC ground-truth csv (`#timestamp [ns], p_x, p_y, p_z, q_w, q_x, q_y, q_z, ...`):
/// stamps are converted to seconds (`t_ns / 1e9`, as evo does), the quaternion is scalar-first
/// and normalised, further columns are ignored. Every line must have as many columns as the first,
/// and at least 8.
///
/// # Errors
/// The file and line of a ragged line, a non-number, a bad quaternion or a timestamp that goes
/// backwards; an empty file.
pub fn read_euroc(path: &Path) -> Result<Trajectory, FormatError> {
    let lines = data_lines(path)?;
    if lines.is_empty() {
        return Err(FormatError::file(path, "no poses in file"));
    }
    let mut traj = Trajectory::new();
    let mut last = f64::NEG_INFINITY;
    let mut columns = None;
    for (n, l) in &lines {
        let v = parse_floats(path, *n, l, columns)?;
        if v.len() < 8 {
            return Err(FormatError::line(
                path,
                *n,
                format!("expected at least 8 numbers, found {}", v.len()),
            ));
        }
        columns = Some(v.len());
        let t = v[0] / 1e9;
        if t < last {
            return Err(FormatError::line(path, *n, "timestamps must not decrease"));
        }
        last = t;
        let q = quat_from_xyzw(path, *n, &[v[5], v[6], v[7], v[4]])?;
        traj.push(t, Se3::new(q, Vec3::new(v[1], v[2], v[3])));
    }
    Ok(traj)
}

/// Reads a TUM trajectory: `timestamp tx ty tz qx qy qz qw` per line.
///
/// # Errors
/// The file and line of a malformed line, a bad quaternion, or a timestamp that goes backwards.
pub fn read_tum(path: &Path) -> Result<Trajectory, FormatError> {
    let lines = data_lines(path)?;
    if lines.is_empty() {
        return Err(FormatError::file(path, "no poses in file"));
    }
    let mut traj = Trajectory::new();
    let mut last = f64::NEG_INFINITY;
    for (n, l) in &lines {
        let v = parse_floats(path, *n, l, Some(8))?;
        if v[0] < last {
            return Err(FormatError::line(path, *n, "timestamps must not decrease"));
        }
        last = v[0];
        let q = quat_from_xyzw(path, *n, &v[4..8])?;
        traj.push(v[0], Se3::new(q, Vec3::new(v[1], v[2], v[3])));
    }
    Ok(traj)
}

/// Reads a TartanAir pose file (`tx ty tz qx qy qz qw`, NED) and converts every pose to camera
/// axes, giving `world_from_cam` with both frames in the camera convention.
///
/// # Errors
/// The file and line of a malformed line or a bad quaternion.
pub fn read_tartanair_poses(path: &Path) -> Result<Vec<Se3>, FormatError> {
    let lines = data_lines(path)?;
    if lines.is_empty() {
        return Err(FormatError::file(path, "no poses in file"));
    }
    lines
        .iter()
        .map(|(n, l)| {
            let v = parse_floats(path, *n, l, Some(7))?;
            let q = quat_from_xyzw(path, *n, &v[3..7])?;
            Ok(pose_cam_from_ned(&Se3::new(q, Vec3::new(v[0], v[1], v[2]))))
        })
        .collect()
}

fn create(path: &Path) -> Result<std::io::BufWriter<std::fs::File>, FormatError> {
    Ok(std::io::BufWriter::new(super::text::create_file(path)?))
}

fn quat_xyzw(q: &Quat) -> [f64; 4] {
    [q.i, q.j, q.k, q.w]
}

/// One line of a pose file in `format` (with its newline), exactly as the writers below write
/// it; `stamp` is used by TUM only. `None` for EuRoC, which is an input-only format here.
pub fn format_pose_line(format: PoseFormat, stamp: f64, p: &Se3) -> Option<String> {
    match format {
        PoseFormat::Kitti => {
            let m = p.to_matrix3x4();
            let line: Vec<String> = m.iter().map(|v| format!("{v:.12e}")).collect();
            Some(line.join(" ") + "\n")
        }
        PoseFormat::Tum => {
            let q = quat_xyzw(&p.rotation);
            let tr = p.translation;
            Some(format!(
                "{stamp:.9} {:.12} {:.12} {:.12} {:.12} {:.12} {:.12} {:.12}\n",
                tr.x, tr.y, tr.z, q[0], q[1], q[2], q[3]
            ))
        }
        PoseFormat::TartanAir => {
            let ned = pose_ned_from_cam(p);
            let q = quat_xyzw(&ned.rotation);
            let t = ned.translation;
            Some(format!(
                "{:.15e} {:.15e} {:.15e} {:.15e} {:.15e} {:.15e} {:.15e}\n",
                t.x, t.y, t.z, q[0], q[1], q[2], q[3]
            ))
        }
        PoseFormat::Euroc => None,
    }
}

fn write_lines<'a>(
    path: &Path,
    format: PoseFormat,
    poses: impl Iterator<Item = (f64, &'a Se3)>,
) -> Result<(), FormatError> {
    let mut w = create(path)?;
    for (t, p) in poses {
        let line = format_pose_line(format, t, p).ok_or_else(|| {
            FormatError::file(
                path,
                "EuRoC is an input-only format: write kitti, tum or tartanair",
            )
        })?;
        w.write_all(line.as_bytes())
            .map_err(|e| FormatError::io(path, e))?;
    }
    w.flush().map_err(|e| FormatError::io(path, e))
}

/// Writes poses in KITTI format (`%.12e`, 12 per line).
///
/// # Errors
/// [`FormatError::Io`] if the file cannot be written.
pub fn write_kitti_poses(path: &Path, poses: &[Se3]) -> Result<(), FormatError> {
    write_lines(path, PoseFormat::Kitti, poses.iter().map(|p| (0.0, p)))
}

/// Writes a TUM trajectory.
///
/// # Errors
/// [`FormatError::Io`] if the file cannot be written.
pub fn write_tum(path: &Path, traj: &Trajectory) -> Result<(), FormatError> {
    write_lines(path, PoseFormat::Tum, traj.iter())
}

/// Writes `world_from_cam` poses (camera axes) as a TartanAir pose file, converting to NED.
///
/// # Errors
/// [`FormatError::Io`] if the file cannot be written.
pub fn write_tartanair_poses(path: &Path, poses: &[Se3]) -> Result<(), FormatError> {
    write_lines(path, PoseFormat::TartanAir, poses.iter().map(|p| (0.0, p)))
}

/// Writes a trajectory in `format` so that the file at `path` is at every moment either the
/// previous one or the complete new one: the lines go to `PATH.tmp` (parent folders created),
/// which then replaces `path` by a rename. A process killed while writing leaves no partial file.
///
/// # Errors
/// [`FormatError::Io`] naming the file; [`FormatError::File`] for EuRoC (input-only).
pub fn write_poses_atomic(
    path: &Path,
    format: PoseFormat,
    traj: &Trajectory,
) -> Result<(), FormatError> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = std::path::PathBuf::from(tmp);
    write_lines(&tmp, format, traj.iter())?;
    std::fs::rename(&tmp, path).map_err(|e| FormatError::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn ned_forward_is_camera_z() {
        // A body 2 m forward (NED x) and yawed 90° to the right (about NED z, down).
        let yaw = Quat::from_axis_angle(&Vec3::z_axis(), std::f64::consts::FRAC_PI_2);
        let p_ned = Se3::new(yaw, Vec3::new(2.0, 0.0, 0.0));
        let p_cam = pose_cam_from_ned(&p_ned);
        assert_relative_eq!(p_cam.translation, Vec3::new(0.0, 0.0, 2.0), epsilon = 1e-12);
        // The camera now looks along NED +y (right), which is camera-world +x.
        let optical_axis = p_cam.transform_vector(&Vec3::z());
        assert_relative_eq!(optical_axis, Vec3::x(), epsilon = 1e-12);
        // Round trip.
        assert_relative_eq!(
            pose_ned_from_cam(&p_cam).to_homogeneous(),
            p_ned.to_homogeneous(),
            epsilon = 1e-12
        );
    }
}
