//! Foxglove schema messages (`foxglove.RawImage`, `foxglove.CompressedImage`,
//! `foxglove.CameraCalibration`, `foxglove.PoseInFrame`) in their two common MCAP message
//! encodings, `protobuf` and `json`.
//!
//! # protobuf
//!
//! Decoded from the protobuf wire format by hand (no code generation, no dependency) with the
//! field numbers of the published `foxglove/*.proto` files:
//!
//! | message | fields |
//! |---|---|
//! | `RawImage` | 1 timestamp, 2 width (fixed32), 3 height (fixed32), 4 encoding, 5 step (fixed32), 6 data, 7 frame_id |
//! | `CompressedImage` | 1 timestamp, 2 data, 3 format, 4 frame_id |
//! | `CameraCalibration` | 1 timestamp, 2 width, 3 height (fixed32), 4 distortion_model, 5 D, 6 K, 7 R, 8 P (repeated double), 9 frame_id |
//! | `PoseInFrame` | 1 timestamp, 2 frame_id, 3 pose (`Pose`: 1 position `Vector3` {1 x, 2 y, 3 z}, 2 orientation `Quaternion` {1 x, 2 y, 3 z, 4 w}) |
//! | `google.protobuf.Timestamp` | 1 seconds (int64), 2 nanos (int32) |
//!
//! Unknown fields are skipped, repeated doubles are accepted packed and unpacked, and a field
//! with the wrong wire type is an error. The schema's `FileDescriptorSet` is not consulted.
//!
//! # json
//!
//! Field names as in the Foxglove JSON schemas: `timestamp: {sec, nsec}`, `bytes` fields as
//! base64 strings (RFC 4648, padding optional), `D`/`K`/`R`/`P` in upper case.

use super::ros2::{Pose, Time};
use serde::Deserialize;
use std::borrow::Cow;

/// Errors of the Foxglove decoders. Offsets count from the start of the message.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FoxgloveError {
    /// Malformed protobuf wire data.
    #[error("protobuf: at byte {offset}: {message}")]
    Protobuf {
        /// Offset of the problem.
        offset: usize,
        /// What is wrong.
        message: String,
    },
    /// Malformed JSON, or a field of the wrong type.
    #[error("json: {0}")]
    Json(String),
}

type Result<T, E = FoxgloveError> = std::result::Result<T, E>;

/// A `foxglove.RawImage`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RawImage<'a> {
    /// Acquisition time.
    pub timestamp: Time,
    /// Optical frame.
    pub frame_id: String,
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Pixel encoding (`mono8`, `rgb8`, `bgr8`, `8UC1`, `16UC1`, ...; multi-byte values are
    /// little endian).
    pub encoding: String,
    /// Row length in bytes.
    pub step: u32,
    /// Pixel bytes.
    pub data: Cow<'a, [u8]>,
}

/// A `foxglove.CompressedImage`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CompressedImage<'a> {
    /// Acquisition time.
    pub timestamp: Time,
    /// Optical frame.
    pub frame_id: String,
    /// `png`, `jpeg`, `webp`.
    pub format: String,
    /// Compressed file bytes.
    pub data: Cow<'a, [u8]>,
}

/// A `foxglove.CameraCalibration`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CameraCalibration {
    /// Time of the calibration.
    pub timestamp: Time,
    /// Optical frame.
    pub frame_id: String,
    /// Image columns.
    pub width: u32,
    /// Image rows.
    pub height: u32,
    /// `plumb_bob` or `rational_polynomial`.
    pub distortion_model: String,
    /// Distortion coefficients.
    pub d: Vec<f64>,
    /// Row-major 3x3 intrinsics (9 values).
    pub k: Vec<f64>,
    /// Row-major 3x3 rectification (9 values).
    pub r: Vec<f64>,
    /// Row-major 3x4 projection (12 values).
    pub p: Vec<f64>,
}

/// A `foxglove.PoseInFrame`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PoseInFrame {
    /// Time of the pose.
    pub timestamp: Time,
    /// Parent frame.
    pub frame_id: String,
    /// `frame_from_body`.
    pub pose: Pose,
}

// ---------------------------------------------------------------------------------------------
// protobuf wire format

enum Wire<'a> {
    Varint(u64),
    Fixed64(u64),
    Bytes(&'a [u8]),
    Fixed32(u32),
}

struct Proto<'a> {
    data: &'a [u8],
    pos: usize,
    /// Offset of `data[0]` in the whole message (for nested messages).
    base: usize,
}

impl<'a> Proto<'a> {
    fn new(data: &'a [u8], base: usize) -> Self {
        Self { data, pos: 0, base }
    }

    fn err(&self, at: usize, message: impl Into<String>) -> FoxgloveError {
        FoxgloveError::Protobuf {
            offset: self.base + at,
            message: message.into(),
        }
    }

    fn varint(&mut self) -> Result<u64> {
        let start = self.pos;
        let mut v: u64 = 0;
        for shift in (0..64).step_by(7) {
            let Some(&b) = self.data.get(self.pos) else {
                return Err(self.err(start, "message ends inside a varint"));
            };
            self.pos += 1;
            v |= u64::from(b & 0x7F) << shift;
            if b & 0x80 == 0 {
                return Ok(v);
            }
        }
        Err(self.err(start, "varint longer than 10 bytes"))
    }

    fn fixed<const N: usize>(&mut self) -> Result<[u8; N]> {
        let Some(b) = self.data.get(self.pos..self.pos + N) else {
            return Err(self.err(self.pos, format!("message ends inside a {}-byte value", N)));
        };
        self.pos += N;
        let mut a = [0u8; N];
        a.copy_from_slice(b);
        Ok(a)
    }

    /// The next `(field number, offset of the value, value)`, or `None` at the end.
    fn field(&mut self) -> Result<Option<(u64, usize, Wire<'a>)>> {
        if self.pos >= self.data.len() {
            return Ok(None);
        }
        let tag_at = self.pos;
        let tag = self.varint()?;
        let at = self.pos;
        let value = match tag & 7 {
            0 => Wire::Varint(self.varint()?),
            1 => Wire::Fixed64(u64::from_le_bytes(self.fixed::<8>()?)),
            2 => {
                let n = self.varint()?;
                let len = usize::try_from(n).unwrap_or(usize::MAX);
                let start = self.pos;
                if len > self.data.len() - start {
                    return Err(self.err(
                        at,
                        format!(
                            "field {} claims {n} bytes, only {} left",
                            tag >> 3,
                            self.data.len() - start
                        ),
                    ));
                }
                self.pos += len;
                Wire::Bytes(&self.data[start..start + len])
            }
            5 => Wire::Fixed32(u32::from_le_bytes(self.fixed::<4>()?)),
            w => return Err(self.err(tag_at, format!("unsupported wire type {w}"))),
        };
        Ok(Some((tag >> 3, at, value)))
    }

    fn wrong(&self, at: usize, field: u64, want: &str) -> FoxgloveError {
        self.err(at, format!("field {field} should be {want}"))
    }

    fn bytes(&self, at: usize, field: u64, w: Wire<'a>) -> Result<&'a [u8]> {
        match w {
            Wire::Bytes(b) => Ok(b),
            _ => Err(self.wrong(at, field, "length-delimited")),
        }
    }

    fn string(&self, at: usize, field: u64, w: Wire<'a>) -> Result<String> {
        let b = self.bytes(at, field, w)?;
        String::from_utf8(b.to_vec())
            .map_err(|_| self.err(at, format!("field {field} is not UTF-8")))
    }

    fn fixed32(&self, at: usize, field: u64, w: Wire<'a>) -> Result<u32> {
        match w {
            Wire::Fixed32(v) => Ok(v),
            // Tolerate writers that declared the field uint32 (varint).
            Wire::Varint(v) => {
                u32::try_from(v).map_err(|_| self.err(at, format!("field {field} exceeds uint32")))
            }
            _ => Err(self.wrong(at, field, "fixed32")),
        }
    }

    fn double(&self, at: usize, field: u64, w: Wire<'a>) -> Result<f64> {
        match w {
            Wire::Fixed64(v) => Ok(f64::from_bits(v)),
            _ => Err(self.wrong(at, field, "a double")),
        }
    }

    fn doubles(&self, at: usize, field: u64, w: Wire<'a>, out: &mut Vec<f64>) -> Result<()> {
        match w {
            Wire::Fixed64(v) => out.push(f64::from_bits(v)),
            Wire::Bytes(b) => {
                if b.len() % 8 != 0 {
                    return Err(self.err(at, format!("packed doubles of {} bytes", b.len())));
                }
                out.extend(b.chunks_exact(8).map(|c| {
                    let mut a = [0u8; 8];
                    a.copy_from_slice(c);
                    f64::from_le_bytes(a)
                }));
            }
            _ => return Err(self.wrong(at, field, "repeated double")),
        }
        Ok(())
    }

    fn sub(&self, at: usize, field: u64, w: Wire<'a>) -> Result<Proto<'a>> {
        let b = self.bytes(at, field, w)?;
        // `at` is the offset of the length varint; the payload starts after it.
        let start = self.pos - b.len();
        Ok(Proto::new(b, self.base + start))
    }

    fn timestamp(&self, at: usize, field: u64, w: Wire<'a>) -> Result<Time> {
        let mut p = self.sub(at, field, w)?;
        let (mut seconds, mut nanos) = (0i64, 0i64);
        while let Some((f, a, v)) = p.field()? {
            match (f, v) {
                // int64 and int32 are two's-complement varints.
                (1, Wire::Varint(x)) => seconds = x as i64,
                (2, Wire::Varint(x)) => nanos = i64::from(x as i32),
                (1 | 2, _) => return Err(p.wrong(a, f, "a varint")),
                _ => {}
            }
        }
        seconds
            .checked_mul(1_000_000_000)
            .and_then(|s| s.checked_add(nanos))
            .and_then(Time::from_nanos)
            .ok_or_else(|| self.err(at, format!("timestamp {seconds} s {nanos} ns out of range")))
    }
}

fn decode_proto_pose(mut p: Proto<'_>) -> Result<Pose> {
    let mut pose = Pose {
        position: [0.0; 3],
        orientation: [0.0, 0.0, 0.0, 1.0],
    };
    while let Some((f, at, v)) = p.field()? {
        match f {
            1 | 2 => {
                let mut s = p.sub(at, f, v)?;
                while let Some((g, a, w)) = s.field()? {
                    let x = s.double(a, g, w)?;
                    match (f, g) {
                        (1, 1..=3) => pose.position[(g - 1) as usize] = x,
                        (2, 1..=4) => pose.orientation[(g - 1) as usize] = x,
                        _ => {}
                    }
                }
            }
            _ => {}
        }
    }
    Ok(pose)
}

impl<'a> RawImage<'a> {
    /// Decodes a protobuf message (borrowing the pixels).
    ///
    /// # Errors
    /// [`FoxgloveError::Protobuf`] with the byte offset.
    pub fn decode_protobuf(msg: &'a [u8]) -> Result<Self> {
        let mut p = Proto::new(msg, 0);
        let mut out = Self::default();
        while let Some((f, at, v)) = p.field()? {
            match f {
                1 => out.timestamp = p.timestamp(at, f, v)?,
                2 => out.width = p.fixed32(at, f, v)?,
                3 => out.height = p.fixed32(at, f, v)?,
                4 => out.encoding = p.string(at, f, v)?,
                5 => out.step = p.fixed32(at, f, v)?,
                6 => out.data = Cow::Borrowed(p.bytes(at, f, v)?),
                7 => out.frame_id = p.string(at, f, v)?,
                _ => {}
            }
        }
        Ok(out)
    }

    /// Decodes a JSON message.
    ///
    /// # Errors
    /// [`FoxgloveError::Json`].
    pub fn decode_json(msg: &[u8]) -> Result<RawImage<'static>> {
        let j: JsonRawImage = json(msg)?;
        Ok(RawImage {
            timestamp: j.timestamp.time()?,
            frame_id: j.frame_id,
            width: j.width,
            height: j.height,
            encoding: j.encoding,
            step: j.step,
            data: Cow::Owned(base64_decode(&j.data)?),
        })
    }
}

impl<'a> CompressedImage<'a> {
    /// Decodes a protobuf message (borrowing the bytes).
    ///
    /// # Errors
    /// [`FoxgloveError::Protobuf`] with the byte offset.
    pub fn decode_protobuf(msg: &'a [u8]) -> Result<Self> {
        let mut p = Proto::new(msg, 0);
        let mut out = Self::default();
        while let Some((f, at, v)) = p.field()? {
            match f {
                1 => out.timestamp = p.timestamp(at, f, v)?,
                2 => out.data = Cow::Borrowed(p.bytes(at, f, v)?),
                3 => out.format = p.string(at, f, v)?,
                4 => out.frame_id = p.string(at, f, v)?,
                _ => {}
            }
        }
        Ok(out)
    }

    /// Decodes a JSON message.
    ///
    /// # Errors
    /// [`FoxgloveError::Json`].
    pub fn decode_json(msg: &[u8]) -> Result<CompressedImage<'static>> {
        let j: JsonCompressedImage = json(msg)?;
        Ok(CompressedImage {
            timestamp: j.timestamp.time()?,
            frame_id: j.frame_id,
            format: j.format,
            data: Cow::Owned(base64_decode(&j.data)?),
        })
    }
}

impl CameraCalibration {
    /// Decodes a protobuf message.
    ///
    /// # Errors
    /// [`FoxgloveError::Protobuf`] with the byte offset.
    pub fn decode_protobuf(msg: &[u8]) -> Result<Self> {
        let mut p = Proto::new(msg, 0);
        let mut out = Self::default();
        while let Some((f, at, v)) = p.field()? {
            match f {
                1 => out.timestamp = p.timestamp(at, f, v)?,
                2 => out.width = p.fixed32(at, f, v)?,
                3 => out.height = p.fixed32(at, f, v)?,
                4 => out.distortion_model = p.string(at, f, v)?,
                5 => p.doubles(at, f, v, &mut out.d)?,
                6 => p.doubles(at, f, v, &mut out.k)?,
                7 => p.doubles(at, f, v, &mut out.r)?,
                8 => p.doubles(at, f, v, &mut out.p)?,
                9 => out.frame_id = p.string(at, f, v)?,
                _ => {}
            }
        }
        Ok(out)
    }

    /// Decodes a JSON message.
    ///
    /// # Errors
    /// [`FoxgloveError::Json`].
    pub fn decode_json(msg: &[u8]) -> Result<Self> {
        let j: JsonCameraCalibration = json(msg)?;
        Ok(Self {
            timestamp: j.timestamp.time()?,
            frame_id: j.frame_id,
            width: j.width,
            height: j.height,
            distortion_model: j.distortion_model,
            d: j.d,
            k: j.k,
            r: j.r,
            p: j.p,
        })
    }
}

impl PoseInFrame {
    /// Decodes a protobuf message.
    ///
    /// # Errors
    /// [`FoxgloveError::Protobuf`] with the byte offset.
    pub fn decode_protobuf(msg: &[u8]) -> Result<Self> {
        let mut p = Proto::new(msg, 0);
        let mut out = Self {
            pose: Pose {
                position: [0.0; 3],
                orientation: [0.0, 0.0, 0.0, 1.0],
            },
            ..Self::default()
        };
        while let Some((f, at, v)) = p.field()? {
            match f {
                1 => out.timestamp = p.timestamp(at, f, v)?,
                2 => out.frame_id = p.string(at, f, v)?,
                3 => out.pose = decode_proto_pose(p.sub(at, f, v)?)?,
                _ => {}
            }
        }
        Ok(out)
    }

    /// Decodes a JSON message.
    ///
    /// # Errors
    /// [`FoxgloveError::Json`].
    pub fn decode_json(msg: &[u8]) -> Result<Self> {
        let j: JsonPoseInFrame = json(msg)?;
        let p = j.pose.position;
        let q = j.pose.orientation;
        Ok(Self {
            timestamp: j.timestamp.time()?,
            frame_id: j.frame_id,
            pose: Pose {
                position: [p.x, p.y, p.z],
                orientation: [q.x, q.y, q.z, q.w],
            },
        })
    }
}

// ---------------------------------------------------------------------------------------------
// JSON

fn json<'de, T: Deserialize<'de>>(msg: &'de [u8]) -> Result<T> {
    serde_json::from_slice(msg).map_err(|e| FoxgloveError::Json(e.to_string()))
}

#[derive(Deserialize, Default)]
#[serde(default)]
struct JsonTime {
    sec: i64,
    nsec: i64,
}

impl JsonTime {
    fn time(&self) -> Result<Time> {
        self.sec
            .checked_mul(1_000_000_000)
            .and_then(|s| s.checked_add(self.nsec))
            .and_then(Time::from_nanos)
            .ok_or_else(|| {
                FoxgloveError::Json(format!(
                    "timestamp {} s {} ns out of range",
                    self.sec, self.nsec
                ))
            })
    }
}

#[derive(Deserialize, Default)]
#[serde(default)]
struct JsonRawImage {
    timestamp: JsonTime,
    frame_id: String,
    width: u32,
    height: u32,
    encoding: String,
    step: u32,
    data: String,
}

#[derive(Deserialize, Default)]
#[serde(default)]
struct JsonCompressedImage {
    timestamp: JsonTime,
    frame_id: String,
    format: String,
    data: String,
}

#[derive(Deserialize, Default)]
#[serde(default)]
struct JsonCameraCalibration {
    timestamp: JsonTime,
    frame_id: String,
    width: u32,
    height: u32,
    distortion_model: String,
    #[serde(rename = "D")]
    d: Vec<f64>,
    #[serde(rename = "K")]
    k: Vec<f64>,
    #[serde(rename = "R")]
    r: Vec<f64>,
    #[serde(rename = "P")]
    p: Vec<f64>,
}

#[derive(Deserialize, Default)]
#[serde(default)]
struct JsonXyz {
    x: f64,
    y: f64,
    z: f64,
}

#[derive(Deserialize)]
#[serde(default)]
struct JsonQuat {
    x: f64,
    y: f64,
    z: f64,
    w: f64,
}

impl Default for JsonQuat {
    fn default() -> Self {
        Self {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }
    }
}

#[derive(Deserialize, Default)]
#[serde(default)]
struct JsonPose {
    position: JsonXyz,
    orientation: JsonQuat,
}

#[derive(Deserialize, Default)]
#[serde(default)]
struct JsonPoseInFrame {
    timestamp: JsonTime,
    frame_id: String,
    pose: JsonPose,
}

/// Decodes standard base64 (RFC 4648 §4, `+/`, padding optional, ASCII whitespace ignored).
///
/// # Errors
/// [`FoxgloveError::Json`] naming the offset of the first invalid character.
pub fn base64_decode(s: &str) -> Result<Vec<u8>> {
    let mut out = Vec::with_capacity(s.len() / 4 * 3 + 3);
    let (mut acc, mut bits) = (0u32, 0u32);
    let mut padding = false;
    for (i, c) in s.bytes().enumerate() {
        let v = match c {
            b'A'..=b'Z' => c - b'A',
            b'a'..=b'z' => c - b'a' + 26,
            b'0'..=b'9' => c - b'0' + 52,
            b'+' => 62,
            b'/' => 63,
            b'=' => {
                padding = true;
                continue;
            }
            b' ' | b'\n' | b'\r' | b'\t' => continue,
            _ => {
                return Err(FoxgloveError::Json(format!(
                    "base64: invalid character {:?} at offset {i}",
                    char::from(c)
                )));
            }
        };
        if padding {
            return Err(FoxgloveError::Json(format!(
                "base64: data after padding at offset {i}"
            )));
        }
        acc = (acc << 6) | u32::from(v);
        bits += 6;
        if bits >= 8 {
            bits -= 8;
            out.push((acc >> bits) as u8);
            acc &= (1 << bits) - 1;
        }
    }
    if bits >= 6 {
        return Err(FoxgloveError::Json("base64: truncated final group".into()));
    }
    Ok(out)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn base64_known_vectors() {
        // RFC 4648 §10 test vectors.
        for (plain, enc) in [
            ("", ""),
            ("f", "Zg=="),
            ("fo", "Zm8="),
            ("foo", "Zm9v"),
            ("foob", "Zm9vYg=="),
            ("fooba", "Zm9vYmE="),
            ("foobar", "Zm9vYmFy"),
        ] {
            assert_eq!(base64_decode(enc).unwrap(), plain.as_bytes(), "{enc}");
        }
        assert_eq!(base64_decode("Zm9vYg").unwrap(), b"foob");
        assert_eq!(base64_decode("/+8=").unwrap(), [0xFF, 0xEF]);
        assert!(
            base64_decode("Zm9v!")
                .unwrap_err()
                .to_string()
                .contains("offset 4")
        );
        assert!(base64_decode("Z").is_err());
    }

    #[test]
    fn raw_image_protobuf_by_hand() {
        // timestamp {seconds: 3, nanos: 500}, width 2, height 1, encoding "mono8", step 2,
        // data [7, 9], frame_id "c".
        let msg = [
            0x0A, 0x05, 0x08, 0x03, 0x10, 0xF4,
            0x03, // 1: Timestamp {1: 3, 2: 500 (varint F4 03)}
            0x15, 2, 0, 0, 0, // 2: fixed32 2
            0x1D, 1, 0, 0, 0, // 3: fixed32 1
            0x22, 5, b'm', b'o', b'n', b'o', b'8', // 4: "mono8"
            0x2D, 2, 0, 0, 0, // 5: fixed32 2
            0x32, 2, 7, 9, // 6: bytes
            0x3A, 1, b'c', // 7: "c"
            0x40, 0x01, // unknown field 8 (varint), skipped
        ];
        let img = RawImage::decode_protobuf(&msg).unwrap();
        assert_eq!(
            img.timestamp,
            Time {
                sec: 3,
                nanosec: 500
            }
        );
        assert_eq!((img.width, img.height, img.step), (2, 1, 2));
        assert_eq!(img.encoding, "mono8");
        assert_eq!(img.frame_id, "c");
        assert_eq!(&*img.data, &[7, 9]);
        // Cut inside the encoding string: the error names the offset of its length.
        let e = RawImage::decode_protobuf(&msg[..22]).unwrap_err();
        assert_eq!(
            e,
            FoxgloveError::Protobuf {
                offset: 18,
                message: "field 4 claims 5 bytes, only 3 left".into()
            }
        );
        // Wrong wire type for width.
        let e = RawImage::decode_protobuf(&[0x12, 0x00]).unwrap_err();
        assert!(e.to_string().contains("field 2 should be fixed32"), "{e}");
    }

    #[test]
    fn calibration_and_pose_protobuf_by_hand() {
        let mut msg = vec![0x15, 4, 0, 0, 0, 0x1D, 3, 0, 0, 0]; // width 4, height 3
        // K packed: field 6, wire 2, 9 doubles = 72 bytes.
        msg.extend_from_slice(&[0x32, 72]);
        for v in [500.0f64, 0.0, 2.0, 0.0, 400.0, 1.5, 0.0, 0.0, 1.0] {
            msg.extend_from_slice(&v.to_le_bytes());
        }
        // D unpacked: two separate fixed64 fields 5.
        for v in [0.1f64, -0.05] {
            msg.push(0x29);
            msg.extend_from_slice(&v.to_le_bytes());
        }
        let c = CameraCalibration::decode_protobuf(&msg).unwrap();
        assert_eq!((c.width, c.height), (4, 3));
        assert_eq!(c.k, vec![500.0, 0.0, 2.0, 0.0, 400.0, 1.5, 0.0, 0.0, 1.0]);
        assert_eq!(c.d, vec![0.1, -0.05]);

        // PoseInFrame { frame_id "w", pose { position {x: 1.0}, orientation {w: 1.0} } }
        let mut pose = vec![0x0A, 9, 0x09];
        pose.extend_from_slice(&1.0f64.to_le_bytes());
        pose.extend_from_slice(&[0x12, 9, 0x21]);
        pose.extend_from_slice(&1.0f64.to_le_bytes());
        let mut m = vec![0x12, 1, b'w', 0x1A, pose.len() as u8];
        m.extend_from_slice(&pose);
        let p = PoseInFrame::decode_protobuf(&m).unwrap();
        assert_eq!(p.frame_id, "w");
        assert_eq!(p.pose.position, [1.0, 0.0, 0.0]);
        assert_eq!(p.pose.orientation, [0.0, 0.0, 0.0, 1.0]);
    }

    #[test]
    fn json_messages() {
        let img = RawImage::decode_json(
            br#"{"timestamp":{"sec":1,"nsec":2},"frame_id":"cam","width":2,"height":1,
                "encoding":"rgb8","step":6,"data":"AQIDBAUG"}"#,
        )
        .unwrap();
        assert_eq!(img.timestamp, Time { sec: 1, nanosec: 2 });
        assert_eq!(&*img.data, &[1, 2, 3, 4, 5, 6]);
        let c = CameraCalibration::decode_json(
            br#"{"width":4,"height":3,"distortion_model":"plumb_bob","D":[0,0,0,0,0],
                "K":[500,0,2,0,400,1.5,0,0,1]}"#,
        )
        .unwrap();
        assert_eq!(c.k[4], 400.0);
        let p = PoseInFrame::decode_json(
            br#"{"timestamp":{"sec":0,"nsec":5},"frame_id":"world",
                "pose":{"position":{"x":1,"y":2,"z":3},"orientation":{"x":0,"y":0,"z":0,"w":1}}}"#,
        )
        .unwrap();
        assert_eq!(p.pose.position, [1.0, 2.0, 3.0]);
        let e = CompressedImage::decode_json(br#"{"data": 5}"#).unwrap_err();
        assert!(matches!(e, FoxgloveError::Json(_)));
    }
}
