//! MCAP bags (ROS 2 and Foxglove) as a streaming [`FrameSource`], plus topic listing
//! ([`McapInfo`]) and pose-topic extraction ([`read_pose_topic`]).
//!
//! # What is read
//!
//! | role | schema (message encoding) |
//! |---|---|
//! | images | `sensor_msgs/msg/Image` (cdr): `mono8`, `8UC1`, `rgb8`, `bgr8`, `rgba8`, `bgra8`, `mono16`/`16UC1` (byte order from `is_bigendian`), any `step` ≥ the row size; `sensor_msgs/msg/CompressedImage` (cdr): png, jpeg; `foxglove.RawImage`, `foxglove.CompressedImage` (protobuf or json) |
//! | intrinsics | `sensor_msgs/msg/CameraInfo` (cdr), `foxglove.CameraCalibration` (protobuf or json) |
//! | ground truth | `geometry_msgs/msg/PoseStamped` (cdr) or `foxglove.PoseInFrame` on a ground-truth topic |
//!
//! CDR is decoded by [`crate::formats::ros2`], Foxglove messages by [`crate::formats::foxglove`].
//!
//! # Topic choice
//!
//! - **Images**: the topic given, else the first image topic (lowest channel id when the bag has
//!   a summary section, else the first one met in the file).
//! - **Intrinsics**: the calibration topic given, else the one in the image topic's namespace
//!   (`/cam/image_raw`, `/cam/image_raw/compressed` and `/cam/camera_info` share `/cam`), else
//!   the only calibration topic. `K` and `D` (`plumb_bob`, or `rational_polynomial` with
//!   `k4 = k5 = k6 = 0`) describe the raw image; for an `image_rect*` topic the rectified
//!   projection `P` is used with zero distortion. Binning and regions of interest are rejected.
//!   The latest calibration message seen when a frame is delivered applies to it;
//!   [`FrameSource::intrinsics`] is the first one.
//! - **Ground truth**: the pose topic given, else the first `PoseStamped` / `PoseInFrame` topic
//!   with a path segment named `ground_truth`, `groundtruth` or `gt`. Each frame gets the pose
//!   whose header stamp is nearest to the image's, when within [`McapOptions::ground_truth_tolerance`]
//!   (10 ms by default), as `world_from_cam` (the pose's frame is taken to be the image's optical
//!   frame and its parent the world).
//!
//! # Streaming
//!
//! The file is read front to back through `mcap`'s sans-io [`LinearReader`]: memory holds one
//! chunk (plus the frames waiting for their ground truth), never the file. A frame is delivered
//! once the bag's log time has passed its own by the ground-truth tolerance, so that a pose
//! logged just after the image can still be attached; this assumes log times are roughly in
//! order, as recorders write them. Opening reads the summary section (when there is one) and
//! the file up to the first calibration message.
//!
//! # Damaged files
//!
//! A chunk is delivered whole or not at all: its CRC is checked and its records are parsed
//! before any of its frames are released. A truncated or corrupt bag therefore yields every
//! frame of the chunks before the damage, then one [`InputError::Decode`] naming the file and
//! the byte offset of the damaged record (for a truncation: the record that runs past the end
//! of the file), then ends. A message that fails to decode (bad CDR, unknown pixel encoding) is
//! reported at its record's offset and the stream goes on. Reading stops at the data-end
//! record, so a file cut inside its summary section still gives all its frames.

use super::{Frame, FrameImage, FrameIndex, FrameSource, InputError, Result};
use crate::formats::{foxglove, ros2};
use flowloop_geometry::{Distortion, PinholeIntrinsics, Se3, Trajectory};
use mcap::McapError;
use mcap::read::ChannelAccumulator;
use mcap::records::{Record, op};
use mcap::sans_io::{
    LinearReadEvent, LinearReader, LinearReaderOptions, SummaryReadEvent, SummaryReader,
    SummaryReaderOptions,
};
use std::collections::{BTreeMap, VecDeque};
use std::fs::File;
use std::io::{BufReader, Read, Seek};
use std::path::{Path, PathBuf};
use std::sync::Arc;

type Channel = Arc<mcap::Channel<'static>>;

/// Bytes of a record's opcode and length fields.
const RECORD_PREFIX: u64 = 9;

// =============================================================================================
// The raw message stream

/// One message, owning its bytes, with the offset of the record that holds it (the chunk, for a
/// chunked message).
struct RawMessage {
    channel: Channel,
    log_time: u64,
    data: Vec<u8>,
    offset: u64,
}

/// Streams the messages of a bag with file offsets, one chunk in memory at a time.
struct MessageStream {
    path: PathBuf,
    file: BufReader<File>,
    file_len: u64,
    reader: LinearReader,
    /// Offset of the next top-level record.
    pos: u64,
    records: u64,
    chunks: u64,
    accumulator: ChannelAccumulator<'static>,
    /// Channels in order of first appearance.
    channel_order: Vec<Channel>,
    queue: VecDeque<RawMessage>,
    header: Option<mcap::records::Header>,
    done: bool,
}

/// True if `data` is a sequence of whole records (opcode, little-endian `u64` length, body)
/// with nothing left over.
fn records_tile(data: &[u8]) -> bool {
    let mut rest = data;
    while !rest.is_empty() {
        let Some(len) = rest
            .get(1..RECORD_PREFIX as usize)
            .and_then(|b| <[u8; 8]>::try_from(b).ok())
            .map(u64::from_le_bytes)
        else {
            return false;
        };
        let Some(next) = usize::try_from(len)
            .ok()
            .and_then(|l| l.checked_add(RECORD_PREFIX as usize))
        else {
            return false;
        };
        let Some(tail) = rest.get(next..) else {
            return false;
        };
        rest = tail;
    }
    true
}

impl MessageStream {
    fn open(path: &Path) -> Result<Self> {
        let file = File::open(path).map_err(|e| InputError::layout(path, e.to_string()))?;
        let file_len = file
            .metadata()
            .map_err(|e| InputError::layout(path, e.to_string()))?
            .len();
        let limit = usize::try_from(file_len).unwrap_or(usize::MAX).max(64);
        let reader = LinearReader::new_with_options(
            LinearReaderOptions::default()
                .with_emit_chunks(true)
                .with_record_length_limit(limit),
        );
        Ok(Self {
            path: path.to_path_buf(),
            file: BufReader::with_capacity(1 << 16, file),
            file_len,
            reader,
            pos: mcap::MAGIC.len() as u64,
            records: 0,
            chunks: 0,
            accumulator: ChannelAccumulator::default(),
            channel_order: Vec::new(),
            queue: VecDeque::new(),
            header: None,
            done: false,
        })
    }

    fn error(&self, offset: u64, message: String) -> InputError {
        InputError::Decode {
            path: self.path.clone(),
            offset,
            message,
        }
    }

    fn container_error(&self, e: &McapError) -> InputError {
        let at_start = self.records == 0
            && (matches!(e, McapError::BadMagic) || self.file_len < mcap::MAGIC.len() as u64);
        if at_start {
            return self.error(0, format!("not an MCAP file: {e}"));
        }
        match e {
            McapError::UnexpectedEof if self.pos >= self.file_len => self.error(
                self.pos,
                "the file ends here, before its data-end record (truncated bag; everything \
                 before this offset was read)"
                    .into(),
            ),
            McapError::UnexpectedEof => self.error(
                self.pos,
                format!(
                    "the file ends at byte {} inside the record that starts here \
                     (truncated bag; everything before this record was read)",
                    self.file_len
                ),
            ),
            McapError::RecordTooLarge { len, .. }
                if self.pos.saturating_add(RECORD_PREFIX).saturating_add(*len) > self.file_len =>
            {
                self.error(
                    self.pos,
                    format!(
                        "the record here claims {len} bytes, but the file ends at byte {} \
                         (truncated or corrupt bag)",
                        self.file_len
                    ),
                )
            }
            e => self.error(self.pos, format!("corrupt record: {e}")),
        }
    }

    fn remember(&mut self, id: u16) {
        if let Some(c) = self.accumulator.get(id)
            && !self.channel_order.iter().any(|o| o.id == id)
        {
            self.channel_order.push(c);
        }
    }

    /// Handles one record (top level or inside a chunk) other than a chunk.
    fn handle(
        &mut self,
        record: Record<'_>,
        offset: u64,
        sink: &mut Vec<RawMessage>,
    ) -> std::result::Result<(), McapError> {
        match record {
            Record::Header(h) => self.header = Some(h),
            Record::Schema { header, data } => {
                self.accumulator.add_schema_from_slice(header, &data)?
            }
            Record::Channel(c) => {
                let id = c.id;
                self.accumulator.add_channel(c)?;
                self.remember(id);
            }
            Record::Message { header, data } => {
                let channel =
                    self.accumulator
                        .get(header.channel_id)
                        .ok_or(McapError::UnknownChannel(
                            header.sequence,
                            header.channel_id,
                        ))?;
                sink.push(RawMessage {
                    channel,
                    log_time: header.log_time,
                    data: data.into_owned(),
                    offset,
                });
            }
            _ => {}
        }
        Ok(())
    }

    /// Decodes a chunk record (`body` without opcode and length) with a second sans-io reader,
    /// so the record-length limits apply inside the chunk too and the chunk CRC is checked.
    fn read_chunk(&mut self, body: &[u8], offset: u64) -> std::result::Result<(), McapError> {
        let Record::Chunk { header, data } = mcap::parse_record(op::CHUNK, body)? else {
            return Err(McapError::BadIndex);
        };
        // mcap 0.26's linear reader subtracts the records of an uncompressed chunk from its
        // remaining length unchecked (a panic with debug assertions, a wrap without it): they
        // must tile the chunk exactly.
        if header.compression.is_empty() && !records_tile(&data) {
            return Err(McapError::UnexpectedEoc);
        }
        let limit = usize::try_from(header.uncompressed_size.max(body.len() as u64))
            .unwrap_or(usize::MAX)
            .saturating_add(64);
        let mut inner = LinearReader::new_with_options(
            LinearReaderOptions::default()
                .with_skip_start_magic(true)
                .with_skip_end_magic(true)
                .with_validate_chunk_crcs(true)
                .with_record_length_limit(limit),
        );
        let buf = inner.insert(body.len() + RECORD_PREFIX as usize);
        buf[0] = op::CHUNK;
        buf[1..9].copy_from_slice(&(body.len() as u64).to_le_bytes());
        buf[9..].copy_from_slice(body);
        inner.notify_read(body.len() + RECORD_PREFIX as usize);
        let mut sink = Vec::new();
        while let Some(event) = inner.next_event() {
            match event? {
                LinearReadEvent::ReadRequest(_) => inner.notify_read(0),
                LinearReadEvent::Record { opcode, data } if parsed(opcode) => {
                    let record = mcap::parse_record(opcode, data)?;
                    self.handle(record, offset, &mut sink)?;
                }
                LinearReadEvent::Record { .. } => {}
            }
        }
        self.chunks += 1;
        self.queue.extend(sink);
        Ok(())
    }

    /// Reads records until a message is queued or the data section ends.
    fn fill(&mut self) -> Result<()> {
        while self.queue.is_empty() && !self.done {
            self.step()?;
        }
        Ok(())
    }

    /// Acts on one event of the reader: a read request or one record.
    fn step(&mut self) -> Result<()> {
        let event = match self.reader.next_event() {
            None => {
                self.done = true;
                return Ok(());
            }
            Some(Err(e)) => {
                self.done = true;
                return Err(self.container_error(&e));
            }
            Some(Ok(event)) => event,
        };
        match event {
            LinearReadEvent::ReadRequest(n) => {
                let buf = self.reader.insert(n);
                let got = loop {
                    match self.file.read(buf) {
                        Ok(k) => break k,
                        Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                        Err(e) => {
                            self.done = true;
                            return Err(self.error(self.pos, format!("read error: {e}")));
                        }
                    }
                };
                self.reader.notify_read(got);
            }
            LinearReadEvent::Record { opcode, data } => {
                let offset = self.pos;
                let len = data.len() as u64;
                // The record borrows the reader's buffer: copy what is needed out of it.
                let result = match opcode {
                    op::CHUNK => {
                        let body = data.to_vec();
                        self.read_chunk(&body, offset)
                    }
                    op::DATA_END => {
                        self.done = true;
                        Ok(())
                    }
                    // Records the reader does not use are skipped unparsed.
                    other if !parsed(other) => Ok(()),
                    _ => {
                        let owned = mcap::parse_record(opcode, data).map(Record::into_owned);
                        let mut sink = Vec::new();
                        let r = owned.and_then(|rec| self.handle(rec, offset, &mut sink));
                        self.queue.extend(sink);
                        r
                    }
                };
                if let Err(e) = result {
                    self.done = true;
                    let what = if opcode == op::CHUNK {
                        "chunk"
                    } else {
                        "record"
                    };
                    return Err(self.error(offset, format!("corrupt {what}: {e}")));
                }
                self.records += 1;
                self.pos = offset + RECORD_PREFIX + len;
            }
        }
        Ok(())
    }

    fn next_message(&mut self) -> Option<Result<RawMessage>> {
        if let Err(e) = self.fill() {
            return Some(Err(e));
        }
        self.queue.pop_front().map(Ok)
    }
}

/// Reads the summary section through seeks, without reading the data section. `None` when the
/// file has no summary or it cannot be read (a truncated file).
fn read_summary(path: &Path) -> Option<mcap::Summary> {
    let mut f = File::open(path).ok()?;
    let size = f.metadata().ok()?.len();
    if !summary_records_are_sound(&mut f, size)? {
        return None;
    }
    let mut reader =
        SummaryReader::new_with_options(SummaryReaderOptions::default().with_file_size(size));
    while let Some(event) = reader.next_event() {
        match event.ok()? {
            SummaryReadEvent::ReadRequest(n) => {
                let got = f.read(reader.insert(n)).ok()?;
                reader.notify_read(got);
            }
            SummaryReadEvent::SeekRequest(to) => {
                let pos = f.seek(to).ok()?;
                reader.notify_seeked(pos);
            }
        }
    }
    reader.finish()
}

/// Walks the summary section's record headers (opcode, length) from the footer's
/// `summary_start` to the footer: `Some(true)` when every record fits in the section and is of
/// a kind that belongs there (schema, channel and the indexes / statistics), or the file has no
/// summary; `Some(false)` otherwise, and then the summary is not handed to `mcap`'s parser,
/// which panics on a short attachment record there (mcap 0.26, `read.rs:176`; found by the
/// `mcap` fuzz target). `None` when the file cannot be read.
fn summary_records_are_sound(f: &mut File, size: u64) -> Option<bool> {
    // Footer record (opcode, u64 length 20, summary_start, summary_offset_start, crc) + magic.
    const FOOTER_LEN: u64 = 1 + 8 + 20;
    let Some(footer_at) = size.checked_sub(FOOTER_LEN + 8) else {
        return Some(true); // too short for a footer: mcap reports that
    };
    let mut footer = [0u8; FOOTER_LEN as usize];
    f.seek(std::io::SeekFrom::Start(footer_at)).ok()?;
    f.read_exact(&mut footer).ok()?;
    let le = |b: &[u8]| u64::from_le_bytes(b.try_into().unwrap_or([0; 8]));
    // mcap reads the footer's fields at fixed offsets whatever its length field says.
    if footer[0] != op::FOOTER {
        return Some(true); // not a footer: mcap reports that
    }
    let start = le(&footer[9..17]);
    if start == 0 {
        return Some(true); // no summary section
    }
    if start >= footer_at {
        return Some(false);
    }
    let mut section = vec![0u8; usize::try_from(footer_at - start).ok()?];
    f.seek(std::io::SeekFrom::Start(start)).ok()?;
    f.read_exact(&mut section).ok()?;
    let mut at = 0usize;
    while at < section.len() {
        let Some(header) = section.get(at..at + 9) else {
            return Some(false);
        };
        let summary_kind = matches!(
            header[0],
            op::SCHEMA
                | op::CHANNEL
                | op::CHUNK_INDEX
                | op::ATTACHMENT_INDEX
                | op::METADATA_INDEX
                | op::STATISTICS
                | op::SUMMARY_OFFSET
        );
        let end = usize::try_from(le(&header[1..9]))
            .ok()
            .and_then(|n| (at + 9).checked_add(n));
        match end {
            Some(end) if summary_kind && end <= section.len() => at = end,
            _ => return Some(false),
        }
    }
    Some(true)
}

// =============================================================================================
// Message kinds

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Enc {
    Protobuf,
    Json,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    RosImage,
    RosCompressedImage,
    RosCameraInfo,
    RosPoseStamped,
    RosPoseWithCovariance,
    RosOdometry,
    FoxRawImage(Enc),
    FoxCompressedImage(Enc),
    FoxCalibration(Enc),
    FoxPose(Enc),
}

impl Kind {
    fn of(channel: &mcap::Channel<'_>) -> Option<Self> {
        let schema = channel.schema.as_ref()?.name.as_str();
        match channel.message_encoding.as_str() {
            "cdr" => {
                let s = schema.replace("/msg/", "/");
                Some(match s.as_str() {
                    "sensor_msgs/Image" => Self::RosImage,
                    "sensor_msgs/CompressedImage" => Self::RosCompressedImage,
                    "sensor_msgs/CameraInfo" => Self::RosCameraInfo,
                    "geometry_msgs/PoseStamped" => Self::RosPoseStamped,
                    "geometry_msgs/PoseWithCovarianceStamped" => Self::RosPoseWithCovariance,
                    "nav_msgs/Odometry" => Self::RosOdometry,
                    _ => return None,
                })
            }
            enc @ ("protobuf" | "json") => {
                let e = if enc == "json" {
                    Enc::Json
                } else {
                    Enc::Protobuf
                };
                Some(match schema {
                    "foxglove.RawImage" => Self::FoxRawImage(e),
                    "foxglove.CompressedImage" => Self::FoxCompressedImage(e),
                    "foxglove.CameraCalibration" => Self::FoxCalibration(e),
                    "foxglove.PoseInFrame" => Self::FoxPose(e),
                    _ => return None,
                })
            }
            _ => None,
        }
    }

    fn is_image(self) -> bool {
        matches!(
            self,
            Self::RosImage
                | Self::RosCompressedImage
                | Self::FoxRawImage(_)
                | Self::FoxCompressedImage(_)
        )
    }

    fn is_calibration(self) -> bool {
        matches!(self, Self::RosCameraInfo | Self::FoxCalibration(_))
    }

    fn is_pose(self) -> bool {
        matches!(
            self,
            Self::RosPoseStamped
                | Self::RosPoseWithCovariance
                | Self::RosOdometry
                | Self::FoxPose(_)
        )
    }
}

fn kind_of(c: &Channel) -> Option<Kind> {
    Kind::of(c)
}

/// The image topic without an image_transport suffix (`/compressed`, ...).
fn image_base(topic: &str) -> &str {
    for suffix in ["/compressed", "/compressedDepth", "/theora", "/zstd"] {
        if let Some(b) = topic.strip_suffix(suffix) {
            return b;
        }
    }
    topic
}

fn namespace(topic: &str) -> &str {
    topic.rsplit_once('/').map_or("", |(ns, _)| ns)
}

fn is_rectified(image_topic: &str) -> bool {
    image_base(image_topic)
        .rsplit('/')
        .next()
        .is_some_and(|leaf| leaf.starts_with("image_rect"))
}

fn is_ground_truth_topic(topic: &str) -> bool {
    topic.split('/').any(|seg| {
        let s = seg.to_ascii_lowercase().replace('-', "_");
        s == "gt" || s.starts_with("ground_truth") || s.starts_with("groundtruth")
    })
}

fn is_auto_ground_truth(c: &Channel) -> bool {
    matches!(kind_of(c), Some(Kind::RosPoseStamped | Kind::FoxPose(_)))
        && is_ground_truth_topic(&c.topic)
}

/// The calibration channel for `image_topic` among `channels`: same namespace, else (when
/// `channels` is complete) the only one.
fn match_calibration<'c>(
    image_topic: &str,
    channels: &'c [Channel],
    complete: bool,
) -> Option<&'c Channel> {
    let cal: Vec<&Channel> = channels
        .iter()
        .filter(|c| kind_of(c).is_some_and(Kind::is_calibration))
        .collect();
    let ns = namespace(image_base(image_topic));
    cal.iter()
        .find(|c| namespace(&c.topic) == ns)
        .or_else(|| (complete && cal.len() == 1).then(|| &cal[0]))
        .copied()
}

// =============================================================================================
// Decoding

struct Calibration {
    width: u32,
    height: u32,
    model: String,
    d: Vec<f64>,
    k: Vec<f64>,
    p: Vec<f64>,
    binning: (u32, u32),
    roi: Option<ros2::RegionOfInterest>,
}

fn decode_calibration(kind: Kind, data: &[u8]) -> std::result::Result<Calibration, String> {
    match kind {
        Kind::RosCameraInfo => {
            let c = ros2::CameraInfo::decode(data).map_err(|e| e.to_string())?;
            Ok(Calibration {
                width: c.width,
                height: c.height,
                model: c.distortion_model,
                d: c.d,
                k: c.k.to_vec(),
                p: c.p.to_vec(),
                binning: (c.binning_x, c.binning_y),
                roi: Some(c.roi),
            })
        }
        Kind::FoxCalibration(enc) => {
            let c = match enc {
                Enc::Protobuf => foxglove::CameraCalibration::decode_protobuf(data),
                Enc::Json => foxglove::CameraCalibration::decode_json(data),
            }
            .map_err(|e| e.to_string())?;
            Ok(Calibration {
                width: c.width,
                height: c.height,
                model: c.distortion_model,
                d: c.d,
                k: c.k,
                p: c.p,
                binning: (0, 0),
                roi: None,
            })
        }
        _ => Err("not a calibration message".into()),
    }
}

/// Pinhole intrinsics from a calibration message (see the module docs for the rules).
fn intrinsics_from_calibration(
    c: &Calibration,
    rectified: bool,
) -> std::result::Result<PinholeIntrinsics, String> {
    if c.binning.0 > 1 || c.binning.1 > 1 {
        return Err(format!(
            "binning {}x{} is not supported",
            c.binning.0, c.binning.1
        ));
    }
    if let Some(roi) = &c.roi {
        let full = roi.width == 0 && roi.height == 0
            || (roi.x_offset == 0
                && roi.y_offset == 0
                && roi.width == c.width
                && roi.height == c.height);
        if !full {
            return Err(format!("a region of interest ({roi:?}) is not supported"));
        }
    }
    let (fx, fy, cx, cy, skew, distortion) = if rectified {
        if c.p.len() != 12 {
            return Err(format!("P has {} values, expected 12", c.p.len()));
        }
        (
            c.p[0],
            c.p[5],
            c.p[2],
            c.p[6],
            c.p[1],
            Distortion::default(),
        )
    } else {
        if c.k.len() != 9 {
            return Err(format!("K has {} values, expected 9", c.k.len()));
        }
        let d = &c.d;
        let model = c.model.as_str();
        let coef = |i: usize| d.get(i).copied().unwrap_or(0.0);
        let known = match model {
            "plumb_bob" | "" => d.len() <= 5,
            "rational_polynomial" => d.len() <= 8 && d.iter().skip(5).all(|v| *v == 0.0),
            _ => false,
        };
        if !known && d.iter().any(|v| *v != 0.0) {
            return Err(format!(
                "distortion model '{model}' with D = {d:?} is not supported (plumb_bob, or \
                 rational_polynomial with k4 = k5 = k6 = 0)"
            ));
        }
        let dist = Distortion {
            k1: coef(0),
            k2: coef(1),
            p1: coef(2),
            p2: coef(3),
            k3: coef(4),
        };
        (c.k[0], c.k[4], c.k[2], c.k[5], c.k[1], dist)
    };
    if fx == 0.0 && fy == 0.0 {
        return Err("the camera is uncalibrated (K is zero)".into());
    }
    if skew.abs() > 1e-9 * fx.abs() {
        return Err(format!("skew {skew} is not supported"));
    }
    PinholeIntrinsics::new(fx, fy, cx, cy, c.width.max(1), c.height.max(1))
        .map(|k| k.with_distortion(distortion))
        .map_err(|e| e.to_string())
}

struct DecodedImage {
    stamp: ros2::Time,
    image: FrameImage,
}

/// Converts raw pixels to a [`FrameImage`].
fn raw_pixels(
    width: u32,
    height: u32,
    encoding: &str,
    step: u32,
    big_endian: bool,
    data: &[u8],
) -> std::result::Result<FrameImage, String> {
    if width == 0 || height == 0 {
        return Err(format!("empty image ({width}x{height})"));
    }
    let bpp: usize = match encoding {
        "mono8" | "8UC1" => 1,
        "mono16" | "16UC1" => 2,
        "rgb8" | "bgr8" => 3,
        "rgba8" | "bgra8" => 4,
        other => {
            return Err(format!(
                "pixel encoding '{other}' is not supported (mono8, 8UC1, mono16, 16UC1, rgb8, \
                 bgr8, rgba8, bgra8)"
            ));
        }
    };
    let (w, h, step) = (width as usize, height as usize, step as usize);
    let row = w
        .checked_mul(bpp)
        .ok_or_else(|| format!("image width {width} overflows"))?;
    if step < row {
        return Err(format!(
            "step {step} is less than width x {bpp} bytes = {row}"
        ));
    }
    let need = step
        .checked_mul(h - 1)
        .and_then(|v| v.checked_add(row))
        .ok_or_else(|| format!("image size {width}x{height} step {step} overflows"))?;
    if data.len() < need {
        return Err(format!(
            "{} data bytes for {width}x{height} {encoding} with step {step} (need {need})",
            data.len()
        ));
    }
    let rows = (0..h).map(|y| &data[y * step..y * step + row]);
    let img = match encoding {
        "mono8" | "8UC1" => {
            let mut px = Vec::with_capacity(w * h);
            rows.for_each(|r| px.extend_from_slice(r));
            image::GrayImage::from_raw(width, height, px).map(FrameImage::Gray)
        }
        "mono16" | "16UC1" => {
            let mut px = Vec::with_capacity(w * h);
            for r in rows {
                px.extend(r.chunks_exact(2).map(|b| {
                    if big_endian {
                        u16::from_be_bytes([b[0], b[1]])
                    } else {
                        u16::from_le_bytes([b[0], b[1]])
                    }
                }));
            }
            image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(width, height, px)
                .map(|g| FrameImage::from_dynamic(image::DynamicImage::ImageLuma16(g)))
        }
        _ => {
            let bgr = encoding.starts_with("bgr");
            let mut px = Vec::with_capacity(w * h * 3);
            for r in rows {
                for p in r.chunks_exact(bpp) {
                    if bgr {
                        px.extend_from_slice(&[p[2], p[1], p[0]]);
                    } else {
                        px.extend_from_slice(&p[..3]);
                    }
                }
            }
            image::RgbImage::from_raw(width, height, px).map(FrameImage::Rgb)
        }
    };
    img.ok_or_else(|| "pixel buffer size mismatch".into())
}

fn compressed_pixels(format: &str, data: &[u8]) -> std::result::Result<FrameImage, String> {
    let f = format.to_ascii_lowercase();
    let fmt = if f.contains("png") {
        image::ImageFormat::Png
    } else if f.contains("jpeg") || f.contains("jpg") {
        image::ImageFormat::Jpeg
    } else {
        image::guess_format(data)
            .map_err(|_| format!("compressed format '{format}' is not supported (png, jpeg)"))?
    };
    let img = image::load_from_memory_with_format(data, fmt)
        .map_err(|e| format!("cannot decode {format} image: {e}"))?;
    Ok(FrameImage::from_dynamic(img))
}

fn decode_image(kind: Kind, data: &[u8]) -> std::result::Result<DecodedImage, String> {
    let s = |e: &dyn std::fmt::Display| e.to_string();
    match kind {
        Kind::RosImage => {
            let m = ros2::Image::decode(data).map_err(|e| s(&e))?;
            Ok(DecodedImage {
                stamp: m.header.stamp,
                image: raw_pixels(
                    m.width,
                    m.height,
                    &m.encoding,
                    m.step,
                    m.is_bigendian,
                    m.data,
                )?,
            })
        }
        Kind::RosCompressedImage => {
            let m = ros2::CompressedImage::decode(data).map_err(|e| s(&e))?;
            Ok(DecodedImage {
                stamp: m.header.stamp,
                image: compressed_pixels(&m.format, m.data)?,
            })
        }
        Kind::FoxRawImage(enc) => {
            let m = match enc {
                Enc::Protobuf => foxglove::RawImage::decode_protobuf(data),
                Enc::Json => foxglove::RawImage::decode_json(data),
            }
            .map_err(|e| s(&e))?;
            Ok(DecodedImage {
                stamp: m.timestamp,
                image: raw_pixels(m.width, m.height, &m.encoding, m.step, false, &m.data)?,
            })
        }
        Kind::FoxCompressedImage(enc) => {
            let m = match enc {
                Enc::Protobuf => foxglove::CompressedImage::decode_protobuf(data),
                Enc::Json => foxglove::CompressedImage::decode_json(data),
            }
            .map_err(|e| s(&e))?;
            Ok(DecodedImage {
                stamp: m.timestamp,
                image: compressed_pixels(&m.format, &m.data)?,
            })
        }
        _ => Err("not an image message".into()),
    }
}

fn decode_pose(kind: Kind, data: &[u8]) -> std::result::Result<(ros2::Time, Se3), String> {
    let s = |e: &dyn std::fmt::Display| e.to_string();
    let (stamp, pose) = match kind {
        Kind::RosPoseStamped => {
            let m = ros2::PoseStamped::decode(data).map_err(|e| s(&e))?;
            (m.header.stamp, m.pose)
        }
        Kind::RosPoseWithCovariance => {
            let m = ros2::decode_pose_with_covariance_stamped(data).map_err(|e| s(&e))?;
            (m.header.stamp, m.pose)
        }
        Kind::RosOdometry => {
            let m = ros2::decode_odometry(data).map_err(|e| s(&e))?;
            (m.header.stamp, m.pose)
        }
        Kind::FoxPose(enc) => {
            let m = match enc {
                Enc::Protobuf => foxglove::PoseInFrame::decode_protobuf(data),
                Enc::Json => foxglove::PoseInFrame::decode_json(data),
            }
            .map_err(|e| s(&e))?;
            (m.timestamp, m.pose)
        }
        _ => return Err("not a pose message".into()),
    };
    Ok((stamp, pose.to_se3()?))
}

// =============================================================================================
// The frame source

/// Which pose topic gives ground truth.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub enum GroundTruthTopic {
    /// The first `PoseStamped` / `PoseInFrame` topic with a ground-truth name (module docs).
    #[default]
    Auto,
    /// This topic (`PoseStamped`, `PoseWithCovarianceStamped`, `Odometry` or `PoseInFrame`).
    Topic(String),
    /// No ground truth.
    None,
}

/// Options of [`McapSource::open_with`].
#[derive(Clone, Debug)]
pub struct McapOptions {
    /// Image topic; `None` = the first image topic.
    pub topic: Option<String>,
    /// Calibration topic; `None` = the one matching the image topic.
    pub camera_info_topic: Option<String>,
    /// Ground-truth pose topic.
    pub ground_truth: GroundTruthTopic,
    /// Intrinsics to use instead of the bag's calibration messages (for bags without them).
    pub intrinsics: Option<PinholeIntrinsics>,
    /// Largest stamp difference between an image and its ground-truth pose, seconds.
    pub ground_truth_tolerance: f64,
}

impl Default for McapOptions {
    fn default() -> Self {
        Self {
            topic: None,
            camera_info_topic: None,
            ground_truth: GroundTruthTopic::Auto,
            intrinsics: None,
            ground_truth_tolerance: 0.010,
        }
    }
}

enum Pending {
    Frame {
        index: usize,
        stamp: ros2::Time,
        log_time: u64,
        offset: u64,
        image: FrameImage,
    },
    Error(InputError),
}

/// Frames of one image topic of an MCAP bag, streamed (see the [module docs](self)).
pub struct McapSource {
    path: PathBuf,
    stream: MessageStream,
    image_topic: String,
    image_kind: Kind,
    calibration_topic: Option<String>,
    rectified: bool,
    ground_truth: GroundTruthTopic,
    ground_truth_used: Option<String>,
    opened_intrinsics: PinholeIntrinsics,
    current_intrinsics: PinholeIntrinsics,
    fixed_intrinsics: bool,
    tolerance_ns: i64,
    pending: VecDeque<Pending>,
    poses: VecDeque<(i64, Se3)>,
    next_index: usize,
    last_log_time: u64,
    stream_done: bool,
    len_hint: Option<usize>,
}

impl std::fmt::Debug for McapSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("McapSource")
            .field("path", &self.path)
            .field("image_topic", &self.image_topic)
            .field("calibration_topic", &self.calibration_topic)
            .field("ground_truth_topic", &self.ground_truth_used)
            .field("next_index", &self.next_index)
            .finish_non_exhaustive()
    }
}

fn topic_list(channels: &[Channel], pred: impl Fn(Kind) -> bool) -> String {
    list(
        channels
            .iter()
            .filter(|c| kind_of(c).is_some_and(&pred))
            .map(|c| c.topic.clone())
            .collect(),
    )
}

fn all_topics(channels: &[Channel]) -> String {
    list(channels.iter().map(|c| c.topic.clone()).collect())
}

fn list(mut t: Vec<String>) -> String {
    t.sort();
    t.dedup();
    if t.is_empty() {
        "none".into()
    } else {
        t.join(", ")
    }
}

impl McapSource {
    /// Opens `path` reading images from `topic` (default: the first image topic), with the
    /// default [`McapOptions`].
    ///
    /// ```
    /// use flowloop_io::input::{FrameSource, McapSource};
    /// # let data = std::env::var_os("FLOWLOOP_SHARED_DATA").map_or_else(
    /// #     || std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"),
    /// #     std::path::PathBuf::from,
    /// # );
    ///
    /// // A ROS 2 bag of KITTI 00: `sensor_msgs/Image` with its `CameraInfo`.
    /// let bag = data.join("mcap/kitti00-ros2-raw/kitti00_f0-29_ros2_raw.mcap");
    /// let mut source = McapSource::open(&bag, None)?;
    /// let k = source.intrinsics();
    /// assert_eq!((k.width, k.height), (1241, 376));
    /// let frames = source.by_ref().collect::<Result<Vec<_>, _>>()?;
    /// assert_eq!(frames.len(), 30);
    /// # Ok::<(), flowloop_io::input::InputError>(())
    /// ```
    ///
    /// # Errors
    /// As [`McapSource::open_with`].
    pub fn open(path: &Path, topic: Option<&str>) -> Result<Self> {
        Self::open_with(
            path,
            &McapOptions {
                topic: topic.map(str::to_owned),
                ..McapOptions::default()
            },
        )
    }

    /// Opens `path`: reads the summary (when present) and the bag up to the first calibration
    /// message of the chosen image topic.
    ///
    /// # Errors
    /// [`InputError::Layout`] when the file cannot be opened, has no (such) image topic or no
    /// calibration for it (list of the topics it has in the message); [`InputError::Decode`]
    /// with the byte offset when the bag is damaged before the first calibration message or
    /// that message cannot be used.
    pub fn open_with(path: &Path, options: &McapOptions) -> Result<Self> {
        let summary = read_summary(path);
        let mut summary_channels: Vec<Channel> = summary
            .as_ref()
            .map(|s| s.channels.values().cloned().collect())
            .unwrap_or_default();
        summary_channels.sort_by_key(|c| c.id);

        let mut pre = MessageStream::open(path)?;
        let mut image: Option<Channel> = None;
        let mut calib: Option<Channel> = None;
        let mut intrinsics: Option<PinholeIntrinsics> = options.intrinsics;
        // First calibration message per topic (for the "only calibration topic" fallback).
        let mut first_cal: BTreeMap<String, (u64, Vec<u8>, Kind)> = BTreeMap::new();

        let resolve = |chs: &[Channel],
                       complete: bool,
                       image: &mut Option<Channel>,
                       calib: &mut Option<Channel>|
         -> Result<()> {
            if image.is_none() {
                *image = match &options.topic {
                    Some(t) => {
                        let found = chs.iter().find(|c| &c.topic == t);
                        if let Some(c) = found
                            && !kind_of(c).is_some_and(Kind::is_image)
                        {
                            let schema = c.schema.as_ref().map_or("none", |s| s.name.as_str());
                            return Err(InputError::layout(
                                path,
                                format!(
                                    "topic {t} has schema {schema} ({}), not an image type; \
                                     image topics: {}",
                                    c.message_encoding,
                                    topic_list(chs, Kind::is_image)
                                ),
                            ));
                        }
                        found.cloned()
                    }
                    None => chs
                        .iter()
                        .find(|c| kind_of(c).is_some_and(Kind::is_image))
                        .cloned(),
                };
            }
            if let Some(img) = image.as_ref()
                && calib.is_none()
                && options.intrinsics.is_none()
            {
                *calib = match &options.camera_info_topic {
                    Some(t) => chs
                        .iter()
                        .find(|c| &c.topic == t && kind_of(c).is_some_and(Kind::is_calibration))
                        .cloned(),
                    None => match_calibration(&img.topic, chs, complete).cloned(),
                };
            }
            Ok(())
        };

        if !summary_channels.is_empty() {
            resolve(&summary_channels, true, &mut image, &mut calib)?;
            // With the full channel list known, a missing calibration is an error right away
            // rather than after reading the whole file.
            if let Some(img) = &image
                && calib.is_none()
                && options.intrinsics.is_none()
            {
                return Err(InputError::layout(
                    path,
                    format!(
                        "no calibration topic{} for image topic {} (calibration topics: {}); \
                         give the intrinsics in McapOptions",
                        options
                            .camera_info_topic
                            .as_ref()
                            .map_or(String::new(), |t| format!(" {t}")),
                        img.topic,
                        topic_list(&summary_channels, Kind::is_calibration)
                    ),
                ));
            }
            if image.is_none() {
                return Err(InputError::layout(
                    path,
                    match &options.topic {
                        Some(t) => format!(
                            "no topic {t}; image topics: {}",
                            topic_list(&summary_channels, Kind::is_image)
                        ),
                        None => format!(
                            "no image topic (sensor_msgs/msg/Image, sensor_msgs/msg/CompressedImage, \
                             foxglove.RawImage, foxglove.CompressedImage); topics: {}",
                            all_topics(&summary_channels)
                        ),
                    },
                ));
            }
        }

        while intrinsics.is_none() || image.is_none() {
            let msg = match pre.next_message() {
                Some(m) => m?,
                None => break,
            };
            if summary_channels.is_empty() {
                let seen = pre.channel_order.clone();
                resolve(&seen, false, &mut image, &mut calib)?;
            }
            let Some(kind) = kind_of(&msg.channel) else {
                continue;
            };
            if !kind.is_calibration() || intrinsics.is_some() {
                continue;
            }
            first_cal
                .entry(msg.channel.topic.clone())
                .or_insert_with(|| (msg.offset, msg.data.clone(), kind));
            if let (Some(img), Some(c)) = (&image, &calib)
                && c.topic == msg.channel.topic
            {
                let cal = decode_calibration(kind, &msg.data).map_err(|e| InputError::Decode {
                    path: path.to_path_buf(),
                    offset: msg.offset,
                    message: format!("{} message: {e}", c.topic),
                })?;
                intrinsics = Some(
                    intrinsics_from_calibration(&cal, is_rectified(&img.topic)).map_err(|e| {
                        InputError::Decode {
                            path: path.to_path_buf(),
                            offset: msg.offset,
                            message: format!("{} message: {e}", c.topic),
                        }
                    })?,
                );
            }
        }
        let all = if summary_channels.is_empty() {
            pre.channel_order.clone()
        } else {
            summary_channels.clone()
        };
        let Some(image) = image else {
            return Err(InputError::layout(
                path,
                match &options.topic {
                    Some(t) => format!(
                        "no topic {t}; image topics: {}",
                        topic_list(&all, Kind::is_image)
                    ),
                    None => format!("no image topic; topics: {}", all_topics(&all)),
                },
            ));
        };
        // Fallback at the end of a summary-less file: the only calibration topic seen.
        if intrinsics.is_none()
            && calib.is_none()
            && options.camera_info_topic.is_none()
            && first_cal.len() == 1
            && let Some((topic, (offset, data, kind))) = first_cal.iter().next()
        {
            let cal = decode_calibration(*kind, data)
                .and_then(|c| intrinsics_from_calibration(&c, is_rectified(&image.topic)))
                .map_err(|e| InputError::Decode {
                    path: path.to_path_buf(),
                    offset: *offset,
                    message: format!("{topic} message: {e}"),
                })?;
            intrinsics = Some(cal);
            calib = all.iter().find(|c| &c.topic == topic).cloned();
        }
        let Some(intrinsics) = intrinsics else {
            return Err(InputError::layout(
                path,
                format!(
                    "no calibration message for image topic {} (calibration topics: {}); \
                     give the intrinsics in McapOptions",
                    image.topic,
                    topic_list(&all, Kind::is_calibration)
                ),
            ));
        };
        let image_kind = kind_of(&image).ok_or_else(|| {
            InputError::layout(path, format!("topic {} is not an image topic", image.topic))
        })?;
        let len_hint = summary.as_ref().and_then(|s| {
            s.stats
                .as_ref()?
                .channel_message_counts
                .get(&image.id)
                .and_then(|n| usize::try_from(*n).ok())
        });
        let ground_truth_used = match &options.ground_truth {
            GroundTruthTopic::Topic(t) => Some(t.clone()),
            GroundTruthTopic::None => None,
            GroundTruthTopic::Auto => summary_channels
                .iter()
                .find(|c| is_auto_ground_truth(c))
                .map(|c| c.topic.clone()),
        };
        if !(options.ground_truth_tolerance >= 0.0 && options.ground_truth_tolerance < 1e6) {
            return Err(InputError::layout(
                path,
                format!(
                    "ground-truth tolerance {} s must be in [0, 1e6)",
                    options.ground_truth_tolerance
                ),
            ));
        }
        Ok(Self {
            path: path.to_path_buf(),
            stream: MessageStream::open(path)?,
            rectified: is_rectified(&image.topic),
            image_topic: image.topic.clone(),
            image_kind,
            calibration_topic: if options.intrinsics.is_some() {
                None
            } else {
                calib.map(|c| c.topic.clone())
            },
            ground_truth: options.ground_truth.clone(),
            ground_truth_used,
            opened_intrinsics: intrinsics,
            current_intrinsics: intrinsics,
            fixed_intrinsics: options.intrinsics.is_some(),
            tolerance_ns: (options.ground_truth_tolerance * 1e9).round() as i64,
            pending: VecDeque::new(),
            poses: VecDeque::new(),
            next_index: 0,
            last_log_time: 0,
            stream_done: false,
            len_hint,
        })
    }

    /// The image topic read.
    pub fn image_topic(&self) -> &str {
        &self.image_topic
    }

    /// The calibration topic used, if any (none when intrinsics were given).
    pub fn camera_info_topic(&self) -> Option<&str> {
        self.calibration_topic.as_deref()
    }

    /// The ground-truth topic, once known (from the summary, the options, or the first
    /// ground-truth channel met in a bag without summary).
    pub fn ground_truth_topic(&self) -> Option<&str> {
        self.ground_truth_used.as_deref()
    }

    fn decode_error(&self, msg: &RawMessage, e: impl std::fmt::Display) -> InputError {
        InputError::Decode {
            path: self.path.clone(),
            offset: msg.offset,
            message: format!(
                "{} message (log time {} ns): {e}",
                msg.channel.topic, msg.log_time
            ),
        }
    }

    /// Reads one message from the bag and updates the state.
    fn pump(&mut self) {
        let msg = match self.stream.next_message() {
            None => {
                self.stream_done = true;
                return;
            }
            Some(Err(e)) => {
                self.pending.push_back(Pending::Error(e));
                self.stream_done = true;
                return;
            }
            Some(Ok(m)) => m,
        };
        self.last_log_time = self.last_log_time.max(msg.log_time);
        let topic = msg.channel.topic.as_str();
        let Some(kind) = kind_of(&msg.channel) else {
            return;
        };
        if topic == self.image_topic {
            let index = self.next_index;
            self.next_index += 1;
            let entry = match decode_image(self.image_kind, &msg.data) {
                Ok(d) => Pending::Frame {
                    index,
                    stamp: d.stamp,
                    log_time: msg.log_time,
                    offset: msg.offset,
                    image: d.image,
                },
                Err(e) => Pending::Error(self.decode_error(&msg, e)),
            };
            self.pending.push_back(entry);
        } else if !self.fixed_intrinsics && self.calibration_topic.as_deref() == Some(topic) {
            match decode_calibration(kind, &msg.data)
                .and_then(|c| intrinsics_from_calibration(&c, self.rectified))
            {
                Ok(k) => self.current_intrinsics = k,
                Err(e) => {
                    let err = self.decode_error(&msg, e);
                    self.pending.push_back(Pending::Error(err));
                }
            }
        } else if kind.is_pose() {
            if self.ground_truth_used.is_none()
                && self.ground_truth == GroundTruthTopic::Auto
                && is_auto_ground_truth(&msg.channel)
            {
                self.ground_truth_used = Some(topic.to_owned());
            }
            if self.ground_truth_used.as_deref() == Some(topic) {
                match decode_pose(kind, &msg.data) {
                    Ok((stamp, pose)) => self.poses.push_back((stamp.to_nanos(), pose)),
                    Err(e) => {
                        let err = self.decode_error(&msg, e);
                        self.pending.push_back(Pending::Error(err));
                    }
                }
            }
        }
    }

    fn release(&mut self) -> Option<Result<Frame>> {
        let (index, stamp, offset, image) = match self.pending.pop_front()? {
            Pending::Error(e) => return Some(Err(e)),
            Pending::Frame {
                index,
                stamp,
                offset,
                image,
                ..
            } => (index, stamp, offset, image),
        };
        let t = stamp.to_nanos();
        // Poses older than this frame by more than the tolerance cannot match any later frame.
        while self
            .poses
            .front()
            .is_some_and(|(s, _)| *s < t - self.tolerance_ns)
        {
            self.poses.pop_front();
        }
        let world_from_cam = self
            .poses
            .iter()
            .map(|(s, p)| ((s - t).abs(), p))
            .filter(|(dt, _)| *dt <= self.tolerance_ns)
            .min_by_key(|(dt, _)| *dt)
            .map(|(_, p)| *p);
        let k = self.current_intrinsics;
        if (image.width(), image.height()) != (k.width, k.height) {
            return Some(Err(InputError::Decode {
                path: self.path.clone(),
                offset,
                message: format!(
                    "{} frame {index} is {}x{} but its calibration is for {}x{}",
                    self.image_topic,
                    image.width(),
                    image.height(),
                    k.width,
                    k.height
                ),
            }));
        }
        Some(Ok(Frame {
            index: FrameIndex(index),
            timestamp: stamp.to_seconds(),
            image,
            intrinsics: k,
            world_from_cam,
        }))
    }
}

impl Iterator for McapSource {
    type Item = Result<Frame>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            if let Some(front) = self.pending.front() {
                let ready = match front {
                    Pending::Error(_) => true,
                    Pending::Frame { log_time, .. } => {
                        self.stream_done
                            || self.last_log_time
                                > log_time.saturating_add(self.tolerance_ns.unsigned_abs())
                    }
                };
                if ready {
                    return self.release();
                }
            } else if self.stream_done {
                return None;
            }
            self.pump();
        }
    }
}

impl FrameSource for McapSource {
    fn intrinsics(&self) -> PinholeIntrinsics {
        self.opened_intrinsics
    }

    fn len_hint(&self) -> Option<usize> {
        self.len_hint
    }
}

// =============================================================================================
// Pose topics and bag listing

/// The poses of one topic of a bag, streamed in file order as `(stamp in seconds,
/// parent_from_body)`. Topic types: `geometry_msgs/msg/PoseStamped`,
/// `geometry_msgs/msg/PoseWithCovarianceStamped`, `nav_msgs/msg/Odometry` (the pose part) and
/// `foxglove.PoseInFrame`; stamps are the message header times.
///
/// Like [`McapSource`], a damaged bag yields the poses of the chunks before the damage, then one
/// [`InputError::Decode`] with the byte offset, then ends. A topic that never appears gives an
/// [`InputError::Layout`] (listing the pose topics) at the end of the stream.
pub struct PoseTopicReader {
    stream: MessageStream,
    topic: String,
    found: bool,
    finished: bool,
}

impl std::fmt::Debug for PoseTopicReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PoseTopicReader")
            .field("path", &self.stream.path)
            .field("topic", &self.topic)
            .finish_non_exhaustive()
    }
}

impl PoseTopicReader {
    /// Opens `path` for reading `topic`.
    ///
    /// # Errors
    /// [`InputError::Layout`] if the file cannot be opened.
    pub fn open(path: &Path, topic: &str) -> Result<Self> {
        Ok(Self {
            stream: MessageStream::open(path)?,
            topic: topic.to_owned(),
            found: false,
            finished: false,
        })
    }
}

impl Iterator for PoseTopicReader {
    type Item = Result<(f64, Se3)>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.finished {
            return None;
        }
        loop {
            let msg = match self.stream.next_message() {
                Some(Ok(m)) => m,
                Some(Err(e)) => {
                    self.finished = true;
                    return Some(Err(e));
                }
                None => {
                    self.finished = true;
                    if self.found {
                        return None;
                    }
                    return Some(Err(InputError::layout(
                        &self.stream.path,
                        format!(
                            "no messages on {}; pose topics: {}",
                            self.topic,
                            topic_list(&self.stream.channel_order, Kind::is_pose)
                        ),
                    )));
                }
            };
            if msg.channel.topic != self.topic {
                continue;
            }
            let path = &self.stream.path;
            let Some(kind) = kind_of(&msg.channel).filter(|k| k.is_pose()) else {
                self.finished = true;
                return Some(Err(InputError::layout(
                    path,
                    format!(
                        "topic {} has schema {}, not a pose type",
                        self.topic,
                        msg.channel
                            .schema
                            .as_ref()
                            .map_or("none", |s| s.name.as_str())
                    ),
                )));
            };
            self.found = true;
            return Some(
                decode_pose(kind, &msg.data)
                    .map(|(stamp, pose)| (stamp.to_seconds(), pose))
                    .map_err(|e| InputError::Decode {
                        path: path.clone(),
                        offset: msg.offset,
                        message: format!(
                            "{} message (log time {} ns): {e}",
                            self.topic, msg.log_time
                        ),
                    }),
            );
        }
    }
}

/// Reads every pose of `topic` into a [`Trajectory`] (see [`PoseTopicReader`]).
///
/// # Errors
/// The first error of [`PoseTopicReader`].
pub fn read_pose_topic(path: &Path, topic: &str) -> Result<Trajectory> {
    let mut traj = Trajectory::new();
    for item in PoseTopicReader::open(path, topic)? {
        let (t, p) = item?;
        traj.push(t, p);
    }
    Ok(traj)
}

/// One channel of a bag.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub struct TopicInfo {
    /// Topic name.
    pub topic: String,
    /// Channel id.
    pub channel_id: u16,
    /// Schema name (empty for schemaless channels).
    pub schema_name: String,
    /// Schema encoding (`ros2msg`, `protobuf`, `jsonschema`, ...).
    pub schema_encoding: String,
    /// Message encoding (`cdr`, `protobuf`, `json`, ...).
    pub message_encoding: String,
    /// Number of messages.
    pub message_count: u64,
}

/// What a bag holds: header, channels with message counts, time range.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub struct McapInfo {
    /// The file.
    pub path: PathBuf,
    /// File size in bytes.
    pub file_size: u64,
    /// Header profile (`ros2`, ...).
    pub profile: String,
    /// Header library (the writer).
    pub library: String,
    /// True when the counts come from the summary section's statistics, false when the data
    /// section was scanned.
    pub from_summary: bool,
    /// Total messages.
    pub message_count: u64,
    /// Chunks.
    pub chunk_count: u64,
    /// Earliest log time, ns (`None` without messages).
    pub start_time: Option<u64>,
    /// Latest log time, ns.
    pub end_time: Option<u64>,
    /// Channels sorted by topic, then channel id.
    pub topics: Vec<TopicInfo>,
    /// When a scan stopped at a damaged record: the error (file and byte offset). The counts
    /// then cover the data before it.
    pub error: Option<String>,
}

fn topic_info(c: &Channel, count: u64) -> TopicInfo {
    TopicInfo {
        topic: c.topic.clone(),
        channel_id: c.id,
        schema_name: c
            .schema
            .as_ref()
            .map(|s| s.name.clone())
            .unwrap_or_default(),
        schema_encoding: c
            .schema
            .as_ref()
            .map(|s| s.encoding.clone())
            .unwrap_or_default(),
        message_encoding: c.message_encoding.clone(),
        message_count: count,
    }
}

impl McapInfo {
    /// Lists a bag from its summary section (statistics record) when it has one, else by
    /// scanning it ([`McapInfo::scan`]).
    ///
    /// # Errors
    /// [`InputError::Layout`] if the file cannot be opened; [`InputError::Decode`] if the
    /// first record (the header) of a bag with a summary is damaged.
    pub fn read(path: &Path) -> Result<Self> {
        if let Some(summary) = read_summary(path)
            && let Some(stats) = &summary.stats
        {
            let mut stream = MessageStream::open(path)?;
            // The header is the first record; stop right after it.
            while stream.records == 0 && !stream.done {
                stream.step()?;
            }
            let (profile, library) = stream
                .header
                .map(|h| (h.profile, h.library))
                .unwrap_or_default();
            let mut topics: Vec<TopicInfo> = summary
                .channels
                .values()
                .map(|c| {
                    topic_info(
                        c,
                        stats
                            .channel_message_counts
                            .get(&c.id)
                            .copied()
                            .unwrap_or(0),
                    )
                })
                .collect();
            topics.sort_by(|a, b| (&a.topic, a.channel_id).cmp(&(&b.topic, b.channel_id)));
            let any = stats.message_count > 0;
            return Ok(Self {
                path: path.to_path_buf(),
                file_size: stream.file_len,
                profile,
                library,
                from_summary: true,
                message_count: stats.message_count,
                chunk_count: u64::from(stats.chunk_count),
                start_time: any.then_some(stats.message_start_time),
                end_time: any.then_some(stats.message_end_time),
                topics,
                error: None,
            });
        }
        Self::scan(path)
    }

    /// Lists a bag by reading its data section (chunk CRCs checked). A damaged record ends the
    /// scan: the counts cover what came before it and [`McapInfo::error`] says where.
    ///
    /// # Errors
    /// [`InputError::Layout`] if the file cannot be opened.
    pub fn scan(path: &Path) -> Result<Self> {
        let mut stream = MessageStream::open(path)?;
        let mut counts: BTreeMap<u16, u64> = BTreeMap::new();
        let (mut start, mut end): (Option<u64>, Option<u64>) = (None, None);
        let mut total = 0u64;
        let mut error = None;
        while let Some(m) = stream.next_message() {
            let m = match m {
                Ok(m) => m,
                Err(e) => {
                    error = Some(e.to_string());
                    break;
                }
            };
            *counts.entry(m.channel.id).or_default() += 1;
            total += 1;
            start = Some(start.map_or(m.log_time, |s| s.min(m.log_time)));
            end = Some(end.map_or(m.log_time, |e| e.max(m.log_time)));
        }
        let mut topics: Vec<TopicInfo> = stream
            .channel_order
            .iter()
            .map(|c| topic_info(c, counts.get(&c.id).copied().unwrap_or(0)))
            .collect();
        topics.sort_by(|a, b| (&a.topic, a.channel_id).cmp(&(&b.topic, b.channel_id)));
        let (profile, library) = stream
            .header
            .clone()
            .map(|h| (h.profile, h.library))
            .unwrap_or_default();
        Ok(Self {
            path: path.to_path_buf(),
            file_size: stream.file_len,
            profile,
            library,
            from_summary: false,
            message_count: total,
            chunk_count: stream.chunks,
            start_time: start,
            end_time: end,
            topics,
            error,
        })
    }
}

/// The record types [`McapSource`] reads: everything else (attachments, metadata, indexes,
/// statistics) is skipped without parsing. This also keeps outside bytes away from
/// `mcap::parse_record`'s attachment parser, which panics on a short attachment record
/// (mcap 0.26, `read.rs:176`; found by the `mcap` fuzz target).
fn parsed(opcode: u8) -> bool {
    matches!(opcode, op::HEADER | op::SCHEMA | op::CHANNEL | op::MESSAGE)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// `bytes` written to `name` in a new temporary folder (kept alive by the returned guard).
    fn bag_file(name: &str, bytes: &[u8]) -> (tempfile::TempDir, std::path::PathBuf) {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let path = dir.path().join(name);
        std::fs::write(&path, bytes).unwrap_or_else(|e| panic!("{e}"));
        (dir, path)
    }

    /// `fuzz/run.sh` (target `mcap`, minimised input kept here): the magic, then an attachment
    /// record (opcode 0x09) of 41 bytes whose body is too short for its own CRC. mcap 0.26's
    /// `parse_record` panics on it (`read.rs:176`); the source skips attachments unparsed.
    #[test]
    fn a_short_attachment_record_is_not_parsed() {
        #[rustfmt::skip]
        const BAG: [u8; 61] = [
            0x89, 0x4d, 0x43, 0x41, 0x50, 0x30, 0x0d, 0x0a, 0x09, 0x29, 0x00, 0x00, 0x00, 0x00,
            0x00, 0x00, 0x00, 0x04, 0x00, 0x00, 0x00, 0x30, 0x6f, 0x73, 0x1d, 0x00, 0x32, 0x00,
            0xc5, 0x00, 0x4d, 0x00, 0x00, 0x05, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,
            0x01, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x8f, 0xbe,
            0x42, 0x20, 0x7c, 0x20, 0x78,
        ];
        let (_dir, path) = bag_file("attachment.mcap", &BAG);
        // No image topic: an error naming the file, no panic.
        let e = McapSource::open(&path, None).err().map(|e| e.to_string());
        let e = e.unwrap_or_default();
        assert!(e.contains("attachment.mcap"), "{e}");
    }

    /// Found by `fuzz/run.sh 600 mcap`: an uncompressed chunk whose inner record is longer
    /// than the chunk; mcap 0.26's linear reader underflows its remaining length on it.
    #[test]
    fn a_record_longer_than_its_uncompressed_chunk_is_an_error() {
        #[rustfmt::skip]
        const BAG: [u8; 310] = [
            0x89, 0x4d, 0x43, 0x41, 0x50, 0x30, 0x0d, 0x0a, 0x01, 0x29, 0x00, 0x00, 0x00, 0x00,
            0x00, 0x00, 0x00, 0x04, 0x00, 0x00, 0x00, 0x72, 0x6f, 0x73, 0x32, 0x1d, 0x00, 0x00,
            0x00, 0x6d, 0x63, 0x61, 0x70, 0x20, 0x67, 0x6f, 0x20, 0x76, 0x31, 0x2e, 0x3a, 0x38,
            0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x63, 0x61, 0x70, 0x20, 0x31, 0x2e, 0x34,
            0x2e, 0x30, 0x06, 0x84, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x8e, 0xad, 0x18,
            0x9d, 0xdf, 0xef, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0xff, 0xff, 0xff, 0x1f,
            0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x50, 0x30, 0x00, 0x00, 0x00, 0x00, 0x00,
            0x00, 0x01, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,
            0x00, 0x00, 0x00, 0x00, 0x09, 0x00, 0x00, 0x00, 0x00, 0x34, 0x34, 0x34, 0x34, 0x34,
            0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0xff, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,
            0x5b, 0x00, 0x00, 0x04, 0x00, 0x00, 0x00, 0x72, 0x6f, 0x73, 0x32, 0x1d, 0xff, 0xff,
            0xff, 0xff, 0xff, 0xff, 0xff, 0x2c, 0x2c, 0x2c, 0x2c, 0x2c, 0x08, 0x8e, 0xad, 0x18,
            0x9d, 0xdf, 0xef, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34,
            0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34,
            0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34,
            0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34,
            0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34,
            0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0x34, 0xff, 0xff,
            0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x34, 0x00, 0x00, 0x00, 0x21, 0x00, 0x00, 0x00,
            0x00, 0x00, 0x00, 0x00, 0x8b, 0x8b, 0x0a, 0xb3, 0x28, 0x04, 0x02, 0x7f, 0x3f, 0xff,
            0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x20, 0x15, 0xdd, 0x9d, 0x46, 0x3e, 0x21, 0x9d,
            0x19, 0x19, 0xec, 0xb5, 0x00, 0x00, 0x24, 0x19, 0x56, 0x2f, 0x00, 0x00, 0x3a, 0x24,
            0x19, 0x56,
        ];
        let (_dir, path) = bag_file("chunk.mcap", &BAG);
        match McapSource::open(&path, None) {
            Ok(src) => {
                for f in src.take(64) {
                    if let Err(e) = f {
                        assert!(e.to_string().contains("chunk.mcap"), "{e}");
                    }
                }
            }
            Err(e) => assert!(e.to_string().contains("chunk.mcap"), "{e}"),
        }
        assert!(records_tile(&[]));
        assert!(records_tile(&[0x05, 1, 0, 0, 0, 0, 0, 0, 0, 0xaa]));
        assert!(!records_tile(&[0x05, 2, 0, 0, 0, 0, 0, 0, 0, 0xaa]));
        assert!(!records_tile(&[0x05, 0, 0]));
    }

    /// `fuzz/run.sh` (target `mcap`, 10^6-execution run): a footer whose summary section holds
    /// an attachment record too short for its CRC. mcap 0.26's summary reader panics on it
    /// (`read.rs:176`); the source reads such a file without its summary.
    #[test]
    fn a_short_attachment_in_the_summary_is_not_parsed() {
        #[rustfmt::skip]
        const BAG: [u8; 105] = [
            0xd1, 0xd1, 0xd1, 0xd1, 0x43, 0x41, 0x50, 0x02, 0x30, 0x0a, 0x09, 0x29, 0x00, 0x00,
            0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x04, 0x00, 0x00,
            0x01, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x08, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,
            0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xff, 0x00,
            0x1b, 0x00, 0x20, 0x2b, 0x25, 0x00, 0x00, 0x0a, 0x00, 0x00, 0x00, 0x00, 0x02, 0x00,
            0x1b, 0x00, 0x20, 0x2b, 0x00, 0x00, 0x00, 0x0a, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,
            0x00, 0x00, 0x00, 0x35, 0x00, 0x00, 0xfd, 0x02, 0x00, 0x00, 0x00, 0x00, 0x72, 0x89,
            0x4d, 0x43, 0x41, 0x50, 0x30, 0x0d, 0x0a,
        ];
        let (_dir, path) = bag_file("summary.mcap", &BAG);
        assert!(read_summary(&path).is_none());
        if let Err(e) = McapSource::open(&path, None) {
            assert!(e.to_string().contains("summary.mcap"), "{e}");
        }
        // The same with a footer whose length field is not 20 (mcap reads the fields anyway).
        #[rustfmt::skip]
        const BAG2: [u8; 96] = [
            0xd1, 0xd1, 0xd1, 0xd1, 0x43, 0x41, 0x50, 0x02, 0x30, 0x0a, 0x09, 0x29, 0x00, 0x00,
            0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x04, 0x52, 0x00,
            0x01, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x06, 0x00, 0x00, 0x00, 0x04, 0x00, 0x00,
            0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x04,
            0x52, 0x00, 0xd1, 0x02, 0x00, 0x1b, 0x00, 0x20, 0x2b, 0x00, 0x00, 0x00, 0x0a, 0x00,
            0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x30, 0x00, 0x00, 0xfd, 0x02, 0x00,
            0x00, 0x00, 0x00, 0x72, 0x89, 0x4d, 0x43, 0x41, 0x50, 0x30, 0x0d, 0x0a,
        ];
        std::fs::write(&path, BAG2).unwrap_or_else(|e| panic!("{e}"));
        assert!(read_summary(&path).is_none());
        let _ = McapSource::open(&path, None).map(|src| src.take(8).count());
    }

    #[test]
    fn topic_rules() {
        assert_eq!(image_base("/cam/image_raw/compressed"), "/cam/image_raw");
        assert_eq!(namespace("/cam/image_raw"), "/cam");
        assert_eq!(namespace("image"), "");
        assert!(is_rectified("/cam/image_rect_color/compressed"));
        assert!(!is_rectified("/cam/image_raw"));
        assert!(is_ground_truth_topic("/ground_truth/pose"));
        assert!(is_ground_truth_topic("/robot/gt"));
        assert!(is_ground_truth_topic("/Ground-Truth_pose"));
        assert!(!is_ground_truth_topic("/amcl_pose"));
        assert!(!is_ground_truth_topic("/gtx/pose"));
    }

    fn cal(k: [f64; 9], d: Vec<f64>, model: &str) -> Calibration {
        Calibration {
            width: 640,
            height: 480,
            model: model.into(),
            d,
            k: k.to_vec(),
            p: vec![
                400.0, 0.0, 300.0, 0.0, 0.0, 410.0, 200.0, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
            binning: (0, 0),
            roi: Some(ros2::RegionOfInterest::default()),
        }
    }

    #[test]
    fn intrinsics_rules() {
        let k = [500.0, 0.0, 320.0, 0.0, 505.0, 240.0, 0.0, 0.0, 1.0];
        let i = intrinsics_from_calibration(
            &cal(k, vec![0.1, -0.2, 0.01, 0.02, 0.03], "plumb_bob"),
            false,
        )
        .unwrap();
        assert_eq!((i.fx, i.fy, i.cx, i.cy), (500.0, 505.0, 320.0, 240.0));
        assert_eq!((i.width, i.height), (640, 480));
        assert_eq!(i.distortion.k3, 0.03);
        assert_eq!(i.distortion.p2, 0.02);
        // Rectified topics use P and no distortion.
        let r =
            intrinsics_from_calibration(&cal(k, vec![0.1, 0.0, 0.0, 0.0, 0.0], "plumb_bob"), true)
                .unwrap();
        assert_eq!((r.fx, r.fy, r.cx, r.cy), (400.0, 410.0, 300.0, 200.0));
        assert!(r.distortion.is_zero());
        // Unsupported models and uncalibrated cameras are errors, not silently wrong numbers.
        assert!(
            intrinsics_from_calibration(&cal(k, vec![0.1, 0.0, 0.0, 0.0], "equidistant"), false)
                .unwrap_err()
                .contains("equidistant")
        );
        assert!(
            intrinsics_from_calibration(
                &cal(
                    k,
                    vec![0.0, 0.0, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0],
                    "rational_polynomial"
                ),
                false
            )
            .is_err()
        );
        assert!(
            intrinsics_from_calibration(&cal(k, vec![0.0; 8], "rational_polynomial"), false)
                .is_ok()
        );
        assert!(
            intrinsics_from_calibration(&cal([0.0; 9], vec![], ""), false)
                .unwrap_err()
                .contains("uncalibrated")
        );
        let mut b = cal(k, vec![], "");
        b.binning = (2, 2);
        assert!(
            intrinsics_from_calibration(&b, false)
                .unwrap_err()
                .contains("binning")
        );
    }

    #[test]
    fn raw_pixels_respect_step_order_and_endianness() {
        // 2x2 bgr8 with step 8 (2 bytes of row padding).
        let data = [
            1, 2, 3, 4, 5, 6, 0xEE, 0xEE, //
            7, 8, 9, 10, 11, 12, 0xEE, 0xEE,
        ];
        let FrameImage::Rgb(img) = raw_pixels(2, 2, "bgr8", 8, false, &data).unwrap() else {
            panic!("expected rgb");
        };
        assert_eq!(img.get_pixel(0, 0).0, [3, 2, 1]);
        assert_eq!(img.get_pixel(1, 1).0, [12, 11, 10]);
        let FrameImage::Rgb(img) = raw_pixels(2, 2, "rgb8", 8, false, &data).unwrap() else {
            panic!("expected rgb");
        };
        assert_eq!(img.get_pixel(1, 0).0, [4, 5, 6]);
        // mono16 bytes [0x80, 0x00]: 32768 big endian, 128 little endian; to 8 bits by the image
        // crate's (v + 128) / 257: 128 and 0.
        let be = raw_pixels(1, 1, "mono16", 2, true, &[0x80, 0x00]).unwrap();
        let le = raw_pixels(1, 1, "mono16", 2, false, &[0x80, 0x00]).unwrap();
        assert_eq!(be.to_gray().get_pixel(0, 0).0, [128]);
        assert_eq!(le.to_gray().get_pixel(0, 0).0, [0]);
        // Short data, short step and unknown encodings are errors.
        assert!(
            raw_pixels(2, 2, "bgr8", 8, false, &data[..13])
                .unwrap_err()
                .contains("need 14")
        );
        assert!(
            raw_pixels(2, 2, "bgr8", 5, false, &data)
                .unwrap_err()
                .contains("step 5")
        );
        assert!(
            raw_pixels(2, 2, "yuv422", 4, false, &data)
                .unwrap_err()
                .contains("yuv422")
        );
    }
}
