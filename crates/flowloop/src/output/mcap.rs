//! Results as a ROS 2 MCAP bag that plays next to the input bag in Foxglove.
//!
//! # Topics (defaults of [`McapWriterOptions`])
//!
//! | topic | schema | content |
//! |---|---|---|
//! | `/flowloop/pose` | `geometry_msgs/msg/PoseStamped` | the estimated `world_from_cam` of each frame, stamped with the frame's time, `frame_id` = the world frame |
//! | `/flowloop/path` | `nav_msgs/msg/Path` | the whole (corrected) trajectory, written when the caller asks (after each loop closure, and at the end) |
//! | `/flowloop/loop_closures` | `flowloop_msgs/msg/LoopClosure` | one message per accepted loop closure ([`ros2::LOOP_CLOSURE_MSGDEF`] documents the fields) |
//!
//! Messages are CDR (little endian, [`crate::formats::ros2`]) with `ros2msg` schema texts in
//! the file, so Foxglove, `ros2 bag play` and the Python `mcap-ros2-support` decoder read them
//! without flowloop's definitions. Log and publish times equal the header stamps, so the
//! result lines up with the input bag on a shared timeline.
//!
//! # Streaming and durability
//!
//! Messages are written as they arrive into zstd chunks of [`McapWriterOptions::chunk_size`]
//! bytes. [`McapResultWriter::finish`] closes the last chunk and writes the summary (index,
//! statistics). If the writer is dropped without `finish` (an error path returning early, a
//! panic that unwinds), `mcap::Writer`'s `Drop` finishes the file, so everything written is
//! kept as a complete bag; errors in that implicit finish cannot be reported, so call
//! `finish` on the normal path. [`McapResultWriter::flush`] closes the current chunk and
//! flushes the file: after it, a process that is killed outright still leaves every message
//! written so far in complete chunks (readable by flowloop's reader up to the cut, or
//! recoverable with `mcap recover`).

use crate::formats::ros2;
use crate::geometry::{Se3, Sim3, Trajectory, Vec3};
use crate::input::FrameIndex;
use mcap::records::MessageHeader;
use mcap::{McapError, WriteOptions};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Seek, Write};
use std::path::Path;

/// Errors of the MCAP writer.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    /// The output file cannot be created.
    #[error("{path}: cannot create: {source}")]
    Create {
        /// The file.
        path: String,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// Writing a record failed.
    #[error("{path}: cannot write MCAP: {source}")]
    Mcap {
        /// The file (or `<stream>`).
        path: String,
        /// The mcap error.
        #[source]
        source: McapError,
    },
    /// A stamp is negative, not finite or beyond the `int32` seconds of ROS 2 time.
    #[error("stamp {stamp} s cannot be written as a ROS 2 time (0 <= t < 2^31 s)")]
    Stamp {
        /// The stamp in seconds.
        stamp: f64,
    },
}

/// Result alias of this module.
pub type Result<T, E = OutputError> = std::result::Result<T, E>;

/// Topics, frame names and chunking of [`McapResultWriter`].
#[derive(Clone, Debug, PartialEq)]
pub struct McapWriterOptions {
    /// Topic of the per-frame `PoseStamped`.
    pub pose_topic: String,
    /// Topic of the `nav_msgs/msg/Path` snapshots.
    pub path_topic: String,
    /// Topic of the loop-closure events.
    pub loop_topic: String,
    /// `header.frame_id` of every message (the world frame).
    pub world_frame: String,
    /// Compress chunks with zstd.
    pub compress: bool,
    /// Target uncompressed chunk size in bytes.
    pub chunk_size: u64,
}

impl Default for McapWriterOptions {
    fn default() -> Self {
        Self {
            pose_topic: "/flowloop/pose".into(),
            path_topic: "/flowloop/path".into(),
            loop_topic: "/flowloop/loop_closures".into(),
            world_frame: "world".into(),
            compress: true,
            chunk_size: 256 * 1024,
        }
    }
}

/// One accepted loop closure, as written to the loop topic.
#[derive(Clone, Debug, PartialEq)]
pub struct LoopClosureEvent {
    /// Time of the query (newer) keyframe, seconds.
    pub stamp: f64,
    /// Frame index of the query keyframe.
    pub query_index: FrameIndex,
    /// Frame index of the matched (older) keyframe.
    pub match_index: FrameIndex,
    /// Time of the matched keyframe, seconds.
    pub match_stamp: f64,
    /// The measured edge `match_from_query` (scale 1 for an SE(3) edge).
    pub match_from_query: Sim3,
    /// Place-recognition similarity.
    pub score: f64,
    /// Geometric inliers of the verification.
    pub inliers: usize,
    /// World position of the query camera after correction.
    pub query_position: Vec3,
    /// World position of the matched camera after correction.
    pub match_position: Vec3,
}

/// Writes estimated poses, trajectory snapshots and loop closures to an MCAP bag as they
/// arrive (see the [module docs](self)).
pub struct McapResultWriter<W: Write + Seek = BufWriter<File>> {
    writer: Option<mcap::Writer<W>>,
    name: String,
    options: McapWriterOptions,
    pose_channel: u16,
    path_channel: u16,
    loop_channel: u16,
    sequence: [u32; 3],
}

impl<W: Write + Seek> std::fmt::Debug for McapResultWriter<W> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("McapResultWriter")
            .field("name", &self.name)
            .field("options", &self.options)
            .field("messages", &self.sequence)
            .finish_non_exhaustive()
    }
}

fn u32_of(v: usize) -> u32 {
    u32::try_from(v).unwrap_or(u32::MAX)
}

impl McapResultWriter<BufWriter<File>> {
    /// Creates (truncates) `path`, and its missing parent folders, and writes the header, schemas and channels.
    ///
    /// # Errors
    /// [`OutputError::Create`] or [`OutputError::Mcap`] naming the file.
    pub fn create(path: &Path, options: McapWriterOptions) -> Result<Self> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|source| OutputError::Create {
                path: dir.display().to_string(),
                source,
            })?;
        }
        let file = File::create(path).map_err(|source| OutputError::Create {
            path: path.display().to_string(),
            source,
        })?;
        Self::with_name(BufWriter::new(file), options, path.display().to_string())
    }
}

impl<W: Write + Seek> McapResultWriter<W> {
    /// Writes to any seekable stream (for example a `Cursor<Vec<u8>>`).
    ///
    /// # Errors
    /// [`OutputError::Mcap`].
    pub fn new(writer: W, options: McapWriterOptions) -> Result<Self> {
        Self::with_name(writer, options, "<stream>".into())
    }

    fn with_name(writer: W, options: McapWriterOptions, name: String) -> Result<Self> {
        let err = |source| OutputError::Mcap {
            path: name.clone(),
            source,
        };
        let mut w = WriteOptions::new()
            .profile("ros2")
            .library(format!(
                "flowloop/{} {}",
                env!("CARGO_PKG_VERSION"),
                mcap::LIBRARY_IDENTIFIER
            ))
            .compression(if options.compress {
                Some(mcap::Compression::Zstd)
            } else {
                None
            })
            .chunk_size(Some(options.chunk_size.max(1024)))
            .create(writer)
            .map_err(err)?;
        let none = BTreeMap::new();
        let channel = |w: &mut mcap::Writer<W>, name: &str, def: &str, topic: &str| {
            let schema = w.add_schema(name, "ros2msg", def.as_bytes())?;
            w.add_channel(schema, topic, "cdr", &none)
        };
        let pose_channel = channel(
            &mut w,
            ros2::POSE_STAMPED_NAME,
            &ros2::pose_stamped_msgdef(),
            &options.pose_topic,
        )
        .map_err(err)?;
        let path_channel = channel(
            &mut w,
            ros2::PATH_NAME,
            &ros2::path_msgdef(),
            &options.path_topic,
        )
        .map_err(err)?;
        let loop_channel = channel(
            &mut w,
            ros2::LOOP_CLOSURE_NAME,
            &ros2::loop_closure_msgdef(),
            &options.loop_topic,
        )
        .map_err(err)?;
        Ok(Self {
            writer: Some(w),
            name,
            options,
            pose_channel,
            path_channel,
            loop_channel,
            sequence: [0; 3],
        })
    }

    fn mcap_err(&self, source: McapError) -> OutputError {
        OutputError::Mcap {
            path: self.name.clone(),
            source,
        }
    }

    fn header(&self, stamp: f64) -> Result<ros2::Header> {
        let t = ros2::Time::from_seconds(stamp)
            .filter(|t| t.sec >= 0)
            .ok_or(OutputError::Stamp { stamp })?;
        Ok(ros2::Header {
            stamp: t,
            frame_id: self.options.world_frame.clone(),
        })
    }

    fn write(
        &mut self,
        slot: usize,
        channel_id: u16,
        stamp: ros2::Time,
        data: &[u8],
    ) -> Result<()> {
        let log_time = u64::try_from(stamp.to_nanos()).unwrap_or(0);
        let header = MessageHeader {
            channel_id,
            sequence: self.sequence[slot],
            log_time,
            publish_time: log_time,
        };
        let Some(w) = self.writer.as_mut() else {
            return Err(self.mcap_err(McapError::AttemptedWriteAfterFailure));
        };
        let r = w.write_to_known_channel(&header, data);
        r.map_err(|e| self.mcap_err(e))?;
        self.sequence[slot] = self.sequence[slot].wrapping_add(1);
        Ok(())
    }

    /// Writes the estimated `world_from_cam` of the frame at `stamp` (seconds).
    ///
    /// # Errors
    /// [`OutputError::Stamp`] or [`OutputError::Mcap`].
    pub fn write_pose(&mut self, stamp: f64, world_from_cam: &Se3) -> Result<()> {
        let header = self.header(stamp)?;
        let t = header.stamp;
        let msg = ros2::PoseStamped {
            header,
            pose: ros2::Pose::from_se3(world_from_cam),
        };
        self.write(0, self.pose_channel, t, &msg.encode())
    }

    /// Writes the whole trajectory as one `nav_msgs/msg/Path` stamped `stamp`.
    ///
    /// # Errors
    /// [`OutputError::Stamp`] (for `stamp` or a pose's stamp) or [`OutputError::Mcap`].
    pub fn write_path(&mut self, stamp: f64, trajectory: &Trajectory) -> Result<()> {
        let header = self.header(stamp)?;
        let t = header.stamp;
        let poses = trajectory
            .iter()
            .map(|(s, p)| {
                Ok(ros2::PoseStamped {
                    header: self.header(s)?,
                    pose: ros2::Pose::from_se3(p),
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let msg = ros2::Path { header, poses };
        self.write(1, self.path_channel, t, &msg.encode())
    }

    /// Writes one loop-closure event, stamped with the query frame's time.
    ///
    /// # Errors
    /// [`OutputError::Stamp`] or [`OutputError::Mcap`].
    pub fn write_loop_closure(&mut self, event: &LoopClosureEvent) -> Result<()> {
        let header = self.header(event.stamp)?;
        let t = header.stamp;
        let match_stamp = self.header(event.match_stamp)?.stamp;
        let e = &event.match_from_query;
        let msg = ros2::LoopClosure {
            header,
            query_frame: u32_of(event.query_index.get()),
            match_frame: u32_of(event.match_index.get()),
            match_stamp,
            match_from_query: ros2::Pose::from_se3(&Se3::new(e.rotation, e.translation)),
            scale: e.scale,
            score: event.score,
            inliers: u32_of(event.inliers),
            query_position: event.query_position.into(),
            match_position: event.match_position.into(),
        };
        self.write(2, self.loop_channel, t, &msg.encode())
    }

    /// Messages written so far per topic: poses, paths, loop closures.
    pub fn counts(&self) -> [u32; 3] {
        self.sequence
    }

    /// Closes the current chunk and flushes the stream, so that what was written survives a
    /// killed process.
    ///
    /// # Errors
    /// [`OutputError::Mcap`].
    pub fn flush(&mut self) -> Result<()> {
        let Some(w) = self.writer.as_mut() else {
            return Ok(());
        };
        let r = w.flush();
        r.map_err(|e| self.mcap_err(e))
    }

    /// Writes the last chunk and the summary, flushes, and returns the stream.
    ///
    /// # Errors
    /// [`OutputError::Mcap`] (for a file: also when the final flush fails).
    pub fn finish(mut self) -> Result<W> {
        let Some(mut w) = self.writer.take() else {
            return Err(self.mcap_err(McapError::AttemptedWriteAfterFailure));
        };
        w.finish().map_err(|e| self.mcap_err(e))?;
        let mut inner = w.into_inner();
        inner.flush().map_err(|e| self.mcap_err(McapError::Io(e)))?;
        Ok(inner)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use std::io::Cursor;

    #[test]
    fn negative_stamps_are_rejected() {
        let mut w =
            McapResultWriter::new(Cursor::new(Vec::new()), McapWriterOptions::default()).unwrap();
        assert!(matches!(
            w.write_pose(-1.0, &Se3::identity()).unwrap_err(),
            OutputError::Stamp { .. }
        ));
        assert!(matches!(
            w.write_pose(f64::NAN, &Se3::identity()).unwrap_err(),
            OutputError::Stamp { .. }
        ));
        w.write_pose(0.5, &Se3::identity()).unwrap();
        assert_eq!(w.counts(), [1, 0, 0]);
        let bytes = w.finish().unwrap().into_inner();
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        assert_eq!(summary.stats.unwrap().message_count, 1);
    }
}
