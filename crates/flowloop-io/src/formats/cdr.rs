//! OMG CDR serialisation as ROS 2 uses it on the wire and in MCAP bags (`message_encoding: cdr`).
//!
//! # Layout
//!
//! A serialised message starts with a 4-byte *encapsulation header*: a big-endian 16-bit
//! representation identifier followed by two option bytes (ignored when reading, written as 0).
//! The identifiers understood here are
//!
//! | id | name | byte order | largest alignment |
//! |---|---|---|---|
//! | `0x0000` | `CDR_BE` (XCDR1) | big endian | 8 |
//! | `0x0001` | `CDR_LE` (XCDR1) | little endian | 8 |
//! | `0x0006` | `CDR2_BE` (XCDR2, final types) | big endian | 4 |
//! | `0x0007` | `CDR2_LE` (XCDR2, final types) | little endian | 4 |
//!
//! ROS 2 (Fast DDS, Cyclone DDS and the rosbag2 / mcap-ros2 writers) emit XCDR1, which is what
//! [`CdrWriter`] writes. Parameter-list (`PL_CDR*`) and delimited (`D_CDR2*`) encodings, used for
//! mutable and appendable types, are rejected with [`CdrError::Encapsulation`].
//!
//! After the header, every primitive of size `n` is aligned to a multiple of `min(n, max_align)`
//! bytes, **counted from the first byte after the header** (byte 4 of the message). Padding bytes
//! carry no value. Structures are their fields in order, with no padding of their own. A `string`
//! is a `uint32` length that counts the terminating NUL, the UTF-8 bytes, and the NUL. A sequence
//! (`T[]`, `T[<=N]`) is a `uint32` element count followed by the elements; a fixed array (`T[N]`)
//! is the elements alone. `bool` is one byte, 0 or 1.
//!
//! Byte offsets in [`CdrError`] count from the start of the message, header included.

/// Errors of the CDR reader.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CdrError {
    /// The message is shorter than the encapsulation header.
    #[error("CDR message of {len} bytes is shorter than the 4-byte encapsulation header")]
    TooShort {
        /// Message length.
        len: usize,
    },
    /// The representation identifier is not one this reader decodes.
    #[error(
        "unsupported CDR encapsulation {kind:#06x} (supported: CDR_BE/LE 0x0000/0x0001, CDR2_BE/LE 0x0006/0x0007)"
    )]
    Encapsulation {
        /// The representation identifier.
        kind: u16,
    },
    /// The message ends before a value.
    #[error(
        "CDR: at byte {offset}: need {need} bytes for {what}, but the message ends at byte {len}"
    )]
    Eof {
        /// Offset of the value (after alignment).
        offset: usize,
        /// Bytes needed.
        need: usize,
        /// Message length.
        len: usize,
        /// The value being read.
        what: &'static str,
    },
    /// A value is out of range (a bool that is neither 0 nor 1, a string without NUL or not
    /// UTF-8, a sequence longer than the bytes left).
    #[error("CDR: at byte {offset}: {what}: {message}")]
    Invalid {
        /// Offset of the value.
        offset: usize,
        /// The value being read.
        what: &'static str,
        /// What is wrong.
        message: String,
    },
}

/// Result alias of this module.
pub type Result<T, E = CdrError> = std::result::Result<T, E>;

/// Size of the encapsulation header.
pub const HEADER_LEN: usize = 4;

/// A cursor over one CDR-encoded message.
#[derive(Clone, Debug)]
pub struct CdrReader<'a> {
    data: &'a [u8],
    pos: usize,
    big_endian: bool,
    max_align: usize,
}

macro_rules! read_prim {
    ($(#[$doc:meta] $name:ident: $t:ty, $what:literal;)*) => {
        $(
            #[$doc]
            ///
            /// # Errors
            /// [`CdrError::Eof`] if the message ends first.
            pub fn $name(&mut self) -> Result<$t> {
                const N: usize = std::mem::size_of::<$t>();
                let b = self.take_aligned(N, N, $what)?;
                let mut a = [0u8; N];
                a.copy_from_slice(b);
                Ok(if self.big_endian { <$t>::from_be_bytes(a) } else { <$t>::from_le_bytes(a) })
            }
        )*
    };
}

impl<'a> CdrReader<'a> {
    /// Parses the encapsulation header of `message` and positions the cursor after it.
    ///
    /// # Errors
    /// [`CdrError::TooShort`] or [`CdrError::Encapsulation`].
    pub fn new(message: &'a [u8]) -> Result<Self> {
        if message.len() < HEADER_LEN {
            return Err(CdrError::TooShort { len: message.len() });
        }
        let kind = u16::from_be_bytes([message[0], message[1]]);
        let (big_endian, max_align) = match kind {
            0x0000 => (true, 8),
            0x0001 => (false, 8),
            0x0006 => (true, 4),
            0x0007 => (false, 4),
            _ => return Err(CdrError::Encapsulation { kind }),
        };
        Ok(Self {
            data: message,
            pos: HEADER_LEN,
            big_endian,
            max_align,
        })
    }

    /// True for a big-endian message.
    pub fn is_big_endian(&self) -> bool {
        self.big_endian
    }

    /// Offset of the cursor from the start of the message (header included).
    pub fn position(&self) -> usize {
        self.pos
    }

    /// Bytes after the cursor.
    pub fn remaining(&self) -> usize {
        self.data.len() - self.pos
    }

    /// Skips the padding before a value of alignment `n` (capped at the encoding's maximum).
    ///
    /// # Errors
    /// [`CdrError::Eof`] if the padding runs past the end.
    pub fn align(&mut self, n: usize, what: &'static str) -> Result<()> {
        let a = n.min(self.max_align).max(1);
        let rel = self.pos - HEADER_LEN;
        let pad = (a - rel % a) % a;
        if pad > self.remaining() {
            return Err(self.eof(pad, what));
        }
        self.pos += pad;
        Ok(())
    }

    fn eof(&self, need: usize, what: &'static str) -> CdrError {
        CdrError::Eof {
            offset: self.pos,
            need,
            len: self.data.len(),
            what,
        }
    }

    fn take(&mut self, n: usize, what: &'static str) -> Result<&'a [u8]> {
        if n > self.remaining() {
            return Err(self.eof(n, what));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn take_aligned(&mut self, align: usize, n: usize, what: &'static str) -> Result<&'a [u8]> {
        self.align(align, what)?;
        self.take(n, what)
    }

    read_prim! {
        /// Reads a `uint8`.
        u8: u8, "uint8";
        /// Reads an `int8`.
        i8: i8, "int8";
        /// Reads a `uint16`.
        u16: u16, "uint16";
        /// Reads an `int16`.
        i16: i16, "int16";
        /// Reads a `uint32`.
        u32: u32, "uint32";
        /// Reads an `int32`.
        i32: i32, "int32";
        /// Reads a `uint64`.
        u64: u64, "uint64";
        /// Reads an `int64`.
        i64: i64, "int64";
        /// Reads a `float32`.
        f32: f32, "float32";
        /// Reads a `float64`.
        f64: f64, "float64";
    }

    /// Reads a `bool` (one byte, 0 or 1).
    ///
    /// # Errors
    /// [`CdrError::Eof`], or [`CdrError::Invalid`] for another byte value.
    pub fn bool(&mut self) -> Result<bool> {
        let at = self.pos;
        match self.u8()? {
            0 => Ok(false),
            1 => Ok(true),
            v => Err(CdrError::Invalid {
                offset: at,
                what: "bool",
                message: format!("value {v} is neither 0 nor 1"),
            }),
        }
    }

    /// Reads a `string`: a `uint32` length counting the NUL, the bytes, the NUL. A length of 0
    /// (no NUL), which some writers emit for the empty string, is accepted as `""`.
    ///
    /// # Errors
    /// [`CdrError::Eof`], or [`CdrError::Invalid`] if the NUL is missing or the text is not UTF-8.
    pub fn string(&mut self) -> Result<&'a str> {
        let len = self.u32()? as usize;
        if len == 0 {
            return Ok("");
        }
        let at = self.pos;
        let bytes = self.take(len, "string")?;
        let (text, nul) = bytes.split_at(len - 1);
        if nul != [0] {
            return Err(CdrError::Invalid {
                offset: at,
                what: "string",
                message: "missing terminating NUL".into(),
            });
        }
        std::str::from_utf8(text).map_err(|e| CdrError::Invalid {
            offset: at,
            what: "string",
            message: format!("not UTF-8: {e}"),
        })
    }

    /// Reads the `uint32` element count of a sequence whose elements take at least `elem_size`
    /// bytes each, checking that they fit in the rest of the message (so a corrupt count never
    /// allocates).
    ///
    /// # Errors
    /// [`CdrError::Eof`] or [`CdrError::Invalid`].
    pub fn sequence_len(&mut self, elem_size: usize, what: &'static str) -> Result<usize> {
        let at = self.pos;
        let n = self.u32()? as usize;
        if n.saturating_mul(elem_size.max(1)) > self.remaining() {
            return Err(CdrError::Invalid {
                offset: at,
                what,
                message: format!(
                    "sequence of {n} elements does not fit in the {} bytes left",
                    self.remaining()
                ),
            });
        }
        Ok(n)
    }

    /// Reads a `uint8[]` sequence, borrowing its bytes.
    ///
    /// # Errors
    /// [`CdrError::Eof`] or [`CdrError::Invalid`].
    pub fn bytes(&mut self) -> Result<&'a [u8]> {
        let n = self.sequence_len(1, "uint8[]")?;
        self.take(n, "uint8[]")
    }

    /// Reads a fixed array `float64[N]`.
    ///
    /// # Errors
    /// [`CdrError::Eof`].
    pub fn f64_array<const N: usize>(&mut self) -> Result<[f64; N]> {
        let mut out = [0.0; N];
        for v in &mut out {
            *v = self.f64()?;
        }
        Ok(out)
    }

    /// Reads a sequence `float64[]`.
    ///
    /// # Errors
    /// [`CdrError::Eof`] or [`CdrError::Invalid`].
    pub fn f64_sequence(&mut self) -> Result<Vec<f64>> {
        let n = self.sequence_len(8, "float64[]")?;
        (0..n).map(|_| self.f64()).collect()
    }
}

/// Builds one CDR-encoded message (XCDR1, little endian unless asked otherwise).
#[derive(Clone, Debug)]
pub struct CdrWriter {
    buf: Vec<u8>,
    big_endian: bool,
}

impl Default for CdrWriter {
    fn default() -> Self {
        Self::new(false)
    }
}

macro_rules! write_prim {
    ($(#[$doc:meta] $name:ident: $t:ty;)*) => {
        $(
            #[$doc]
            pub fn $name(&mut self, v: $t) -> &mut Self {
                const N: usize = std::mem::size_of::<$t>();
                self.align(N);
                if self.big_endian {
                    self.buf.extend_from_slice(&v.to_be_bytes());
                } else {
                    self.buf.extend_from_slice(&v.to_le_bytes());
                }
                self
            }
        )*
    };
}

impl CdrWriter {
    /// Starts a message with the `CDR_BE` (`big_endian`) or `CDR_LE` encapsulation header.
    pub fn new(big_endian: bool) -> Self {
        let kind: u8 = if big_endian { 0x00 } else { 0x01 };
        Self {
            buf: vec![0x00, kind, 0x00, 0x00],
            big_endian,
        }
    }

    /// Pads with zero bytes to a multiple of `n` (at most 8) after the header.
    pub fn align(&mut self, n: usize) -> &mut Self {
        let a = n.clamp(1, 8);
        let rel = self.buf.len() - HEADER_LEN;
        let pad = (a - rel % a) % a;
        self.buf.resize(self.buf.len() + pad, 0);
        self
    }

    write_prim! {
        /// Writes a `uint8`.
        u8: u8;
        /// Writes an `int8`.
        i8: i8;
        /// Writes a `uint16`.
        u16: u16;
        /// Writes an `int16`.
        i16: i16;
        /// Writes a `uint32`.
        u32: u32;
        /// Writes an `int32`.
        i32: i32;
        /// Writes a `uint64`.
        u64: u64;
        /// Writes an `int64`.
        i64: i64;
        /// Writes a `float32`.
        f32: f32;
        /// Writes a `float64`.
        f64: f64;
    }

    /// Writes a `bool`.
    pub fn bool(&mut self, v: bool) -> &mut Self {
        self.u8(u8::from(v))
    }

    /// Writes a `uint32` sequence length or string length. Lengths above `u32::MAX` cannot be
    /// represented in CDR; they are saturated, which a reader rejects, so callers keep
    /// sequences shorter (every message written by this crate does).
    pub fn len(&mut self, n: usize) -> &mut Self {
        self.u32(u32::try_from(n).unwrap_or(u32::MAX))
    }

    /// Writes a `string` (length with NUL, bytes, NUL).
    pub fn string(&mut self, s: &str) -> &mut Self {
        self.len(s.len() + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
        self
    }

    /// Writes a `uint8[]` sequence.
    pub fn bytes(&mut self, b: &[u8]) -> &mut Self {
        self.len(b.len());
        self.buf.extend_from_slice(b);
        self
    }

    /// Writes a fixed array of `float64` (no length).
    pub fn f64_array(&mut self, v: &[f64]) -> &mut Self {
        for &x in v {
            self.f64(x);
        }
        self
    }

    /// Writes a `float64[]` sequence.
    pub fn f64_sequence(&mut self, v: &[f64]) -> &mut Self {
        self.len(v.len());
        self.f64_array(v)
    }

    /// The encoded message.
    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// `{ uint8 a = 1; uint32 b = 0x01020304; float64 c = 1.5 }`, little endian, by hand:
    /// header `00 01 00 00`; `a` at byte 4; 3 bytes padding so `b` sits at a multiple of 4 after
    /// the header (byte 8); `c` needs a multiple of 8 after the header: byte 12 = 4 + 8, no pad.
    const LE_STRUCT: [u8; 20] = [
        0x00, 0x01, 0x00, 0x00, // encapsulation CDR_LE
        0x01, 0x00, 0x00, 0x00, // a, pad x3
        0x04, 0x03, 0x02, 0x01, // b
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xF8, 0x3F, // c = 1.5 (0x3FF8000000000000)
    ];

    #[test]
    fn little_endian_alignment_by_hand() {
        let mut r = CdrReader::new(&LE_STRUCT).unwrap();
        assert!(!r.is_big_endian());
        assert_eq!(r.u8().unwrap(), 1);
        assert_eq!(r.u32().unwrap(), 0x0102_0304);
        assert_eq!(r.position(), 12);
        assert_eq!(r.f64().unwrap(), 1.5);
        assert_eq!(r.remaining(), 0);
        let mut w = CdrWriter::new(false);
        w.u8(1).u32(0x0102_0304).f64(1.5);
        assert_eq!(w.finish(), LE_STRUCT);
    }

    #[test]
    fn big_endian_and_eight_byte_alignment_counts_from_after_the_header() {
        // { uint16 a = 0x0A0B; float64 b = -2.0 }: b at 8 bytes after the header = byte 12,
        // so 6 bytes of padding follow a (bytes 6..12).
        let bytes = [
            0x00, 0x00, 0x00, 0x00, // CDR_BE
            0x0A, 0x0B, 0, 0, 0, 0, 0, 0, // a + 6 pad
            0xC0, 0x00, 0, 0, 0, 0, 0, 0, // -2.0 big endian
        ];
        let mut r = CdrReader::new(&bytes).unwrap();
        assert!(r.is_big_endian());
        assert_eq!(r.u16().unwrap(), 0x0A0B);
        assert_eq!(r.f64().unwrap(), -2.0);
        let mut w = CdrWriter::new(true);
        w.u16(0x0A0B).f64(-2.0);
        assert_eq!(w.finish(), bytes);
    }

    #[test]
    fn xcdr2_caps_alignment_at_four() {
        // { uint32 a = 7; float64 b = 1.0 } in CDR2_LE: b is 4-aligned, so it follows a directly.
        let mut bytes = vec![0x00, 0x07, 0x00, 0x00, 7, 0, 0, 0];
        bytes.extend_from_slice(&1.0f64.to_le_bytes());
        let mut r = CdrReader::new(&bytes).unwrap();
        assert_eq!(r.u32().unwrap(), 7);
        assert_eq!(r.position(), 8);
        assert_eq!(r.f64().unwrap(), 1.0);
    }

    #[test]
    fn strings_and_sequences_by_hand() {
        // { string s = "ab"; uint8[] d = [9, 8, 7]; float64[] f = [0.5]; bool t = true; string e = "" }
        let bytes = [
            0x00, 0x01, 0x00, 0x00, // CDR_LE
            3, 0, 0, 0, b'a', b'b', 0, // s: length 3 incl NUL (bytes 4..11)
            0, // pad to 4 (byte 11)
            3, 0, 0, 0, 9, 8, 7, // d (bytes 12..19)
            0, // pad to 4 (byte 19)
            1, 0, 0, 0, // f count (bytes 20..24)
            0, 0, 0, 0, // pad: byte 24 is 20 after the header, 0.5 needs a multiple of 8
            0, 0, 0, 0, 0, 0, 0xE0, 0x3F, // 0.5 (bytes 28..36)
            1,    // t (byte 36)
            0, 0, 0, // pad to 4 after the header (byte 40)
            1, 0, 0, 0, 0, // e = "" (length 1, NUL)
        ];
        let mut r = CdrReader::new(&bytes).unwrap();
        assert_eq!(r.string().unwrap(), "ab");
        assert_eq!(r.bytes().unwrap(), &[9, 8, 7]);
        assert_eq!(r.f64_sequence().unwrap(), vec![0.5]);
        assert!(r.bool().unwrap());
        assert_eq!(r.string().unwrap(), "");
        assert_eq!(r.remaining(), 0);
        let mut w = CdrWriter::new(false);
        w.string("ab")
            .bytes(&[9, 8, 7])
            .f64_sequence(&[0.5])
            .bool(true)
            .string("");
        assert_eq!(w.finish(), bytes);
    }

    #[test]
    fn errors_name_the_byte_offset() {
        assert_eq!(
            CdrReader::new(&[0, 1]).unwrap_err(),
            CdrError::TooShort { len: 2 }
        );
        assert_eq!(
            CdrReader::new(&[0, 3, 0, 0]).unwrap_err(),
            CdrError::Encapsulation { kind: 3 }
        );
        // float64 after a uint8: aligned to byte 12, but the message ends at byte 9.
        let mut r = CdrReader::new(&[0, 1, 0, 0, 5, 0, 0, 0, 0]).unwrap();
        r.u8().unwrap();
        let e = r.f64().unwrap_err();
        assert!(matches!(e, CdrError::Eof { offset: 5, .. }), "{e:?}");
        // Sequence count far beyond the message: rejected before any allocation.
        let mut r = CdrReader::new(&[0, 1, 0, 0, 0xFF, 0xFF, 0xFF, 0x7F, 1, 2]).unwrap();
        let e = r.bytes().unwrap_err();
        assert!(matches!(e, CdrError::Invalid { offset: 4, .. }), "{e:?}");
        assert!(e.to_string().contains("at byte 4"), "{e}");
        // String without NUL.
        let mut r = CdrReader::new(&[0, 1, 0, 0, 2, 0, 0, 0, b'a', b'b']).unwrap();
        assert!(matches!(
            r.string().unwrap_err(),
            CdrError::Invalid { offset: 8, .. }
        ));
        // Bool out of range.
        let mut r = CdrReader::new(&[0, 1, 0, 0, 2]).unwrap();
        assert!(matches!(
            r.bool().unwrap_err(),
            CdrError::Invalid { offset: 4, .. }
        ));
    }

    #[test]
    fn writer_round_trips_every_primitive() {
        for be in [false, true] {
            let mut w = CdrWriter::new(be);
            w.i8(-3)
                .i16(-300)
                .u16(60000)
                .i32(-7)
                .u64(u64::MAX - 1)
                .i64(i64::MIN + 1)
                .f32(0.25)
                .f64(std::f64::consts::PI);
            let m = w.finish();
            let mut r = CdrReader::new(&m).unwrap();
            assert_eq!(r.i8().unwrap(), -3);
            assert_eq!(r.i16().unwrap(), -300);
            assert_eq!(r.u16().unwrap(), 60000);
            assert_eq!(r.i32().unwrap(), -7);
            assert_eq!(r.u64().unwrap(), u64::MAX - 1);
            assert_eq!(r.i64().unwrap(), i64::MIN + 1);
            assert_eq!(r.f32().unwrap(), 0.25);
            assert_eq!(r.f64().unwrap(), std::f64::consts::PI);
            assert_eq!(r.remaining(), 0);
        }
    }
}
