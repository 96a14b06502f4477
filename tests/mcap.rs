//! MCAP input and output against the real bags in `../shared/data/mcap` and the KITTI frames
//! they were made from, damaged copies of them, and bags written here.

#![cfg(feature = "mcap")]
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::{shared_data, tempdir};
use flowloop::formats::{read_kitti_poses, ros2};
use flowloop::geometry::{PinholeIntrinsics, Se3, Sim3, Trajectory, Vec3, Vec6};
use flowloop::input::{
    FrameImage, FrameIndex, FrameSource, GroundTruthTopic, InputError, KittiSequence, McapInfo,
    McapOptions, McapSource, PoseTopicReader, read_pose_topic,
};
use flowloop::output::{LoopClosureEvent, McapResultWriter, McapWriterOptions};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

const KITTI_BAG: &str = "mcap/kitti00-ros2-raw/kitti00_f0-29_ros2_raw.mcap";
const TURTLEBOT_BAG: &str = "mcap/turtlebot-nav2-odom-tf/nav2_turtlebot.mcap";

fn kitti_frames() -> Vec<flowloop::input::Frame> {
    let seq = KittiSequence::open(&shared_data("kitti/00-first100"), 0).unwrap();
    seq.take(30).collect::<Result<_, _>>().unwrap()
}

fn assert_pose_close(a: &Se3, b: &Se3, tol: f64, what: &str) {
    let (ma, mb) = (a.to_matrix3x4(), b.to_matrix3x4());
    for j in 0..12 {
        assert!(
            (ma[j] - mb[j]).abs() <= tol,
            "{what}: entry {j}: {} vs {}",
            ma[j],
            mb[j]
        );
    }
}

fn assert_same_frame(got: &flowloop::input::Frame, want: &flowloop::input::Frame) {
    assert_eq!(got.index, want.index);
    assert!(
        (got.timestamp - want.timestamp).abs() < 1e-9,
        "frame {}: stamp {} vs {}",
        want.index,
        got.timestamp,
        want.timestamp
    );
    assert_eq!(got.image, want.image, "frame {} pixels differ", want.index);
}

/// `(chunk start offset, chunk length, image messages in it)` per chunk, in file order, from the
/// `mcap` crate's own indexed reader (an independent reading of the same file).
fn chunk_layout(bytes: &[u8]) -> Vec<(u64, u64, usize)> {
    let summary = mcap::Summary::read(bytes).unwrap().unwrap();
    let mut idx = summary.chunk_indexes.clone();
    idx.sort_by_key(|c| c.chunk_start_offset);
    idx.iter()
        .map(|c| {
            let images = summary
                .stream_chunk(bytes, c)
                .unwrap()
                .filter(|m| m.as_ref().unwrap().channel.topic == "/camera/image_raw")
                .count();
            (c.chunk_start_offset, c.chunk_length, images)
        })
        .collect()
}

fn collect(src: McapSource) -> (Vec<flowloop::input::Frame>, Vec<InputError>) {
    let (mut ok, mut err) = (Vec::new(), Vec::new());
    for item in src {
        match item {
            Ok(f) => {
                assert!(err.is_empty(), "a frame came after an error");
                ok.push(f);
            }
            Err(e) => err.push(e),
        }
    }
    (ok, err)
}

#[test]
fn kitti_bag_equals_the_kitti_pngs_intrinsics_and_poses() {
    let bag = shared_data(KITTI_BAG);
    let src = McapSource::open(&bag, None).unwrap();
    assert_eq!(src.image_topic(), "/camera/image_raw");
    assert_eq!(src.camera_info_topic(), Some("/camera/camera_info"));
    assert_eq!(src.ground_truth_topic(), Some("/ground_truth/pose"));
    assert_eq!(src.len_hint(), Some(30));
    let k = src.intrinsics();
    let kitti = KittiSequence::open(&shared_data("kitti/00-first100"), 0).unwrap();
    let kk = kitti.intrinsics();
    // K.txt: fx = fy = 718.856, cx = 607.1928, cy = 185.2157, 1241x376, no distortion.
    assert_eq!(
        (k.fx, k.fy, k.cx, k.cy),
        (718.856, 718.856, 607.1928, 185.2157)
    );
    assert_eq!((k.fx, k.fy, k.cx, k.cy), (kk.fx, kk.fy, kk.cx, kk.cy));
    assert_eq!((k.width, k.height), (1241, 376));
    assert!(k.distortion.is_zero());

    let gt = read_kitti_poses(&shared_data("kitti/00-first100/poses.txt")).unwrap();
    let want = kitti_frames();
    let (got, errors) = collect(src);
    assert!(errors.is_empty(), "{errors:?}");
    assert_eq!(got.len(), 30);
    for (g, w) in got.iter().zip(&want) {
        assert_same_frame(g, w);
        assert_eq!(g.intrinsics, k);
        // The bag stores the quaternion of poses.txt's R; KITTI's R is orthonormal to ~2e-7
        // (README of the bag), so 1e-6 on every matrix entry.
        let p = g.world_from_cam.expect("ground truth attached");
        assert_pose_close(&p, &gt[g.index.get()], 1e-6, &format!("frame {}", g.index));
        assert_eq!(p.translation, gt[g.index.get()].translation);
    }
    // The topic given explicitly reads the same frames.
    let explicit = McapSource::open(&bag, Some("/camera/image_raw")).unwrap();
    assert_eq!(explicit.count(), 30);
}

#[test]
fn truncated_bag_yields_the_frames_before_the_cut_then_the_offset() {
    let bag = shared_data(KITTI_BAG);
    let bytes = std::fs::read(&bag).unwrap();
    let chunks = chunk_layout(&bytes);
    assert_eq!(chunks.len(), 11);
    let want = kitti_frames();
    let dir = tempdir();
    for k in [1usize, 5, 10] {
        let (start, len, _) = chunks[k];
        let cut = (start + len / 2) as usize;
        let path = dir.path().join(format!("cut{k}.mcap"));
        std::fs::write(&path, &bytes[..cut]).unwrap();
        let before: usize = chunks[..k].iter().map(|c| c.2).sum();
        let (got, errors) = collect(McapSource::open(&path, None).unwrap());
        assert_eq!(got.len(), before, "cut in chunk {k}");
        for (g, w) in got.iter().zip(&want) {
            assert_same_frame(g, w);
        }
        // Every frame but possibly the last got its pose (the last one's may be after the cut).
        assert!(got[..before - 1].iter().all(|f| f.world_from_cam.is_some()));
        assert_eq!(errors.len(), 1, "{errors:?}");
        let e = &errors[0];
        let InputError::Decode {
            path: p,
            offset,
            message,
        } = e
        else {
            panic!("expected a decode error, got {e:?}");
        };
        assert_eq!(p, &path);
        assert_eq!(*offset, start, "the error names the chunk that was cut");
        assert!(message.contains("truncated"), "{message}");
        let text = e.to_string();
        assert!(text.contains(&path.display().to_string()), "{text}");
        assert!(text.contains(&format!("at byte {start}")), "{text}");
        assert!(text.contains(&format!("ends at byte {cut}")), "{text}");
        // Listing the damaged bag counts what is before the cut and says where it stopped.
        let info = McapInfo::read(&path).unwrap();
        assert!(!info.from_summary);
        let images = info
            .topics
            .iter()
            .find(|t| t.topic == "/camera/image_raw")
            .unwrap();
        assert_eq!(images.message_count as usize, before);
        assert_eq!(info.error.as_deref(), Some(text.as_str()));
    }
    // Cut inside the first chunk: nothing can be read, and opening says where.
    let path = dir.path().join("cut0.mcap");
    let (start, len, _) = chunks[0];
    std::fs::write(&path, &bytes[..(start + len / 2) as usize]).unwrap();
    match McapSource::open(&path, None).unwrap_err() {
        InputError::Decode { offset, .. } => assert_eq!(offset, start),
        e => panic!("unexpected {e:?}"),
    }
    // Cut inside the summary section: every frame is still there, and no error.
    let footer = mcap::read::footer(&bytes).unwrap();
    let path = dir.path().join("cut_summary.mcap");
    std::fs::write(&path, &bytes[..footer.summary_start as usize + 20]).unwrap();
    let (got, errors) = collect(McapSource::open(&path, None).unwrap());
    assert_eq!((got.len(), errors.len()), (30, 0));
    // Cut at a record boundary (just before the data-end record): an error at that offset.
    let path = dir.path().join("cut_boundary.mcap");
    let (s10, l10, _) = chunks[10];
    // The message indexes of chunk 10 follow it; cut right after the chunk record.
    std::fs::write(&path, &bytes[..(s10 + l10) as usize]).unwrap();
    let (got, errors) = collect(McapSource::open(&path, None).unwrap());
    assert_eq!(got.len(), 30);
    assert!(
        matches!(&errors[..], [InputError::Decode { offset, .. }] if *offset == s10 + l10),
        "{errors:?}"
    );
}

#[test]
fn corrupt_chunks_give_an_error_at_the_chunk_never_a_panic() {
    let bag = shared_data(KITTI_BAG);
    let bytes = std::fs::read(&bag).unwrap();
    let chunks = chunk_layout(&bytes);
    let dir = tempdir();
    let k = 4;
    let (start, len, _) = chunks[k];
    let before: usize = chunks[..k].iter().map(|c| c.2).sum();
    let s = start as usize;
    // Chunk record: opcode (1), record length (8), message_start_time (8), message_end_time (8),
    // uncompressed_size (8), uncompressed_crc (4), compression string (4 + 4 "zstd"),
    // compressed_size (8), then the zstd data.
    let cases: [(&str, usize, u8); 5] = [
        ("compressed data", s + (len / 2) as usize, 0xFF),
        ("first zstd bytes", s + 53, 0x5A),
        ("crc", s + 33, 0x01),
        ("uncompressed size", s + 31, 0x40),
        ("record length", s + 8, 0x7F),
    ];
    for (what, at, mask) in cases {
        let mut b = bytes.clone();
        for x in &mut b[at..at + 4] {
            *x ^= mask;
        }
        let path = dir.path().join("corrupt.mcap");
        std::fs::write(&path, &b).unwrap();
        let (got, errors) = collect(McapSource::open(&path, None).unwrap());
        assert_eq!(got.len(), before, "{what}: frames before the damaged chunk");
        assert_eq!(errors.len(), 1, "{what}: {errors:?}");
        match &errors[0] {
            InputError::Decode {
                offset, message, ..
            } => {
                assert_eq!(*offset, start, "{what}: {message}");
                assert!(message.contains("corrupt"), "{what}: {message}");
            }
            e => panic!("{what}: unexpected {e:?}"),
        }
    }
}

// Counts cross-checked with the Python mcap package (mcap 1.6.0), both from the summary and by
// streaming every record:
//   python -m venv v && v/bin/pip install mcap mcap-ros2-support
//   v/bin/python -c 'from mcap.reader import make_reader; s = make_reader(open(BAG, "rb")).get_summary();
//     [print(c.topic, s.schemas[c.schema_id].name, s.statistics.channel_message_counts[i]) for i, c in s.channels.items()]'
// gives /odom nav_msgs/msg/Odometry 2639, /tf tf2_msgs/msg/TFMessage 5422,
// /tf_static tf2_msgs/msg/TFMessage 1, /amcl_pose geometry_msgs/msg/PoseWithCovarianceStamped 135
// (8197 messages, 1 chunk); iterating mcap.stream_reader.StreamReader records gives the same.
const TURTLEBOT_TOPICS: [(&str, &str, u64); 4] = [
    (
        "/amcl_pose",
        "geometry_msgs/msg/PoseWithCovarianceStamped",
        135,
    ),
    ("/odom", "nav_msgs/msg/Odometry", 2639),
    ("/tf", "tf2_msgs/msg/TFMessage", 5422),
    ("/tf_static", "tf2_msgs/msg/TFMessage", 1),
];

#[test]
fn mcap_info_lists_the_turtlebot_topics_with_counts() {
    let bag = shared_data(TURTLEBOT_BAG);
    let check = |info: &McapInfo| {
        assert_eq!(info.profile, "ros2");
        assert_eq!(info.message_count, 8197);
        assert_eq!(info.chunk_count, 1);
        assert_eq!(info.start_time, Some(1_778_234_353_382_747_000));
        assert_eq!(info.end_time, Some(1_778_234_450_738_043_000));
        let got: Vec<(&str, &str, u64)> = info
            .topics
            .iter()
            .map(|t| (t.topic.as_str(), t.schema_name.as_str(), t.message_count))
            .collect();
        assert_eq!(got, TURTLEBOT_TOPICS);
        assert!(
            info.topics
                .iter()
                .all(|t| t.message_encoding == "cdr" && t.schema_encoding == "ros2msg")
        );
    };
    let summary = McapInfo::read(&bag).unwrap();
    assert!(summary.from_summary);
    check(&summary);
    let scan = McapInfo::scan(&bag).unwrap();
    assert!(!scan.from_summary);
    assert_eq!(scan.error, None);
    check(&scan);

    // The command line prints the same table.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_flowloop"))
        .arg("mcap-info")
        .arg(&bag)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    for (topic, ty, n) in TURTLEBOT_TOPICS {
        let line = text
            .lines()
            .find(|l| l.split_whitespace().next() == Some(topic))
            .unwrap_or_else(|| panic!("{topic} missing in\n{text}"));
        let cols: Vec<&str> = line.split_whitespace().collect();
        assert_eq!(
            cols,
            [topic, ty, "ros2msg", "cdr", &n.to_string()],
            "{line}"
        );
    }
    assert!(text.contains("8197 messages"), "{text}");
}

#[test]
fn turtlebot_pose_topics_match_the_python_decoder() {
    // Reference from mcap_ros2.reader.read_ros2_messages (mcap-ros2-support 0.6.0):
    // sum of |p_i+1 - p_i| over pose.pose.position, header stamps; evo 1.38.1 reports the same
    // (34.322 m, 96.696 s and 34.450 m, 99.198 s; ../shared/data/mcap/turtlebot-nav2-odom-tf/SOURCE.txt).
    let bag = shared_data(TURTLEBOT_BAG);
    for (topic, n, length, duration, t0, first) in [
        (
            "/odom",
            2639,
            34.321_886_218,
            96.696,
            928.8,
            [-2.801_916_634_061_231_4, 1.097_790_149_129_225_2, 0.0],
        ),
        (
            "/amcl_pose",
            135,
            34.450_230_406,
            99.198,
            924.102,
            [4.365_196_653_967_71, 7.579_351_695_734_543, 0.0],
        ),
    ] {
        let traj = read_pose_topic(&bag, topic).unwrap();
        assert_eq!(traj.len(), n, "{topic}");
        assert!(
            (traj.path_length() - length).abs() < 1e-8,
            "{topic}: {}",
            traj.path_length()
        );
        let s = traj.stamps();
        assert!((s[0] - t0).abs() < 1e-9, "{topic}: {}", s[0]);
        assert!((s[n - 1] - s[0] - duration).abs() < 1e-6, "{topic}");
        assert_eq!(traj.poses()[0].translation, Vec3::from(first), "{topic}");
    }
    // A topic that is not a pose type, or missing, is a clear error.
    let e = read_pose_topic(&bag, "/tf").unwrap_err().to_string();
    assert!(
        e.contains("tf2_msgs/msg/TFMessage") && e.contains("not a pose type"),
        "{e}"
    );
    let e = read_pose_topic(&bag, "/nope").unwrap_err().to_string();
    assert!(e.contains("/amcl_pose, /odom"), "{e}");
    // No image topic: opening as a frame source says so and lists what is there.
    let e = McapSource::open(&bag, None).unwrap_err().to_string();
    assert!(e.contains("no image topic") && e.contains("/odom"), "{e}");
    let e = McapSource::open(&bag, Some("/odom"))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("nav_msgs/msg/Odometry") && e.contains("not an image"),
        "{e}"
    );
}

fn kitti_ground_truth() -> Trajectory {
    let dir = shared_data("kitti/00-first100");
    let seq = KittiSequence::open(&dir, 0).unwrap();
    Trajectory::from_parts(
        seq.timestamps().to_vec(),
        seq.ground_truth().unwrap().to_vec(),
    )
    .unwrap()
}

fn loop_event(i: usize) -> LoopClosureEvent {
    LoopClosureEvent {
        stamp: 9.0 + i as f64,
        query_index: FrameIndex(90 + i),
        match_index: FrameIndex(3 + i),
        match_stamp: 0.25,
        match_from_query: Sim3::new(
            Se3::exp(&Vec6::new(0.1, -0.2, 0.3, 0.01, 0.02, -0.03)).rotation,
            Vec3::new(1.0, 2.0, 3.0),
            1.5,
        ),
        score: 0.8,
        inliers: 120 + i,
        query_position: Vec3::new(1.0, 0.0, 80.0),
        match_position: Vec3::new(0.5, 0.0, 2.0),
    }
}

#[test]
fn written_poses_and_events_read_back_exactly() {
    let gt = kitti_ground_truth();
    let dir = tempdir();
    let path = dir.path().join("result.mcap");
    let mut w = McapResultWriter::create(&path, McapWriterOptions::default()).unwrap();
    for (i, (t, p)) in gt.iter().enumerate() {
        w.write_pose(t, p).unwrap();
        if i == 50 {
            w.write_loop_closure(&loop_event(0)).unwrap();
            w.write_path(t, &gt).unwrap();
        }
    }
    w.write_loop_closure(&loop_event(1)).unwrap();
    assert_eq!(w.counts(), [100, 1, 2]);
    w.finish().unwrap();

    let back = read_pose_topic(&path, "/flowloop/pose").unwrap();
    assert_eq!(back.len(), 100);
    for ((t0, p0), (t1, p1)) in gt.iter().zip(back.iter()) {
        assert!((t0 - t1).abs() < 1e-9);
        assert!((p0.translation - p1.translation).norm() < 1e-9);
        assert!(p0.rotation.angle_to(&p1.rotation) < 1e-9);
    }
    let info = McapInfo::read(&path).unwrap();
    assert!(info.from_summary);
    assert_eq!(info.profile, "ros2");
    let counts: Vec<(&str, &str, u64)> = info
        .topics
        .iter()
        .map(|t| (t.topic.as_str(), t.schema_name.as_str(), t.message_count))
        .collect();
    assert_eq!(
        counts,
        [
            (
                "/flowloop/loop_closures",
                "flowloop_msgs/msg/LoopClosure",
                2
            ),
            ("/flowloop/path", "nav_msgs/msg/Path", 1),
            ("/flowloop/pose", "geometry_msgs/msg/PoseStamped", 100),
        ]
    );
    // The path and loop messages, through the mcap crate's reader and the CDR decoders.
    let bytes = std::fs::read(&path).unwrap();
    let mut loops = Vec::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        match m.channel.topic.as_str() {
            "/flowloop/path" => {
                let p = ros2::Path::decode(&m.data).unwrap();
                assert_eq!(p.poses.len(), 100);
                assert_eq!(p.header.frame_id, "world");
                let last = p.poses[99].pose.to_se3().unwrap();
                assert!((last.translation - gt.poses()[99].translation).norm() < 1e-12);
            }
            "/flowloop/loop_closures" => loops.push(ros2::LoopClosure::decode(&m.data).unwrap()),
            _ => {}
        }
    }
    assert_eq!(loops.len(), 2);
    let e = loop_event(1);
    assert_eq!(
        (loops[1].query_frame, loops[1].match_frame, loops[1].inliers),
        (91, 4, 121)
    );
    assert_eq!(loops[1].scale, 1.5);
    assert_eq!(
        loops[1].header.stamp,
        ros2::Time {
            sec: 10,
            nanosec: 0
        }
    );
    assert_eq!(
        loops[1].match_stamp,
        ros2::Time {
            sec: 0,
            nanosec: 250_000_000
        }
    );
    let rel = loops[1].match_from_query.to_se3().unwrap();
    assert!(rel.rotation.angle_to(&e.match_from_query.rotation) < 1e-12);
    assert_eq!(rel.translation, e.match_from_query.translation);
    assert_eq!(loops[1].query_position, [1.0, 0.0, 80.0]);
}

#[test]
fn a_dropped_writer_keeps_everything_and_a_flushed_one_survives_a_kill() {
    let gt = kitti_ground_truth();
    let dir = tempdir();
    // Dropped without finish (the path an error takes): the bag is complete.
    let path = dir.path().join("dropped.mcap");
    {
        let mut w = McapResultWriter::create(&path, McapWriterOptions::default()).unwrap();
        for (t, p) in gt.iter().take(10) {
            w.write_pose(t, p).unwrap();
        }
    }
    assert_eq!(read_pose_topic(&path, "/flowloop/pose").unwrap().len(), 10);
    assert!(McapInfo::read(&path).unwrap().from_summary);

    // Flushed, then the process "dies": the file as it is on disk after flush() holds the poses
    // in complete chunks; reading gives them all, then a truncation error at the end.
    let path = dir.path().join("live.mcap");
    let copy = dir.path().join("killed.mcap");
    let mut w = McapResultWriter::create(&path, McapWriterOptions::default()).unwrap();
    for (t, p) in gt.iter().take(20) {
        w.write_pose(t, p).unwrap();
    }
    w.flush().unwrap();
    std::fs::copy(&path, &copy).unwrap();
    w.write_pose(50.0, &Se3::identity()).unwrap();
    drop(w);
    let items: Vec<_> = PoseTopicReader::open(&copy, "/flowloop/pose")
        .unwrap()
        .collect();
    assert_eq!(items.len(), 21);
    assert!(items[..20].iter().all(Result::is_ok));
    let len = std::fs::metadata(&copy).unwrap().len();
    match &items[20] {
        Err(InputError::Decode {
            offset, message, ..
        }) => {
            assert_eq!(*offset, len, "{message}");
            assert!(message.contains("truncated"), "{message}");
        }
        other => panic!("unexpected {other:?}"),
    }
    assert_eq!(read_pose_topic(&path, "/flowloop/pose").unwrap().len(), 21);
}

// ---------------------------------------------------------------------------------------------
// Bags written here: other encodings, no summary, compressed images, Foxglove schemas.

fn base64(b: &[u8]) -> String {
    const A: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut s = String::new();
    for c in b.chunks(3) {
        let n = (u32::from(c[0]) << 16)
            | (u32::from(*c.get(1).unwrap_or(&0)) << 8)
            | u32::from(*c.get(2).unwrap_or(&0));
        for i in 0..4 {
            if i <= c.len() {
                s.push(char::from(A[((n >> (18 - 6 * i)) & 63) as usize]));
            } else {
                s.push('=');
            }
        }
    }
    s
}

/// Minimal protobuf encoder for the test bags (field tags per the foxglove `.proto` files).
#[derive(Default)]
struct Pb(Vec<u8>);

impl Pb {
    fn varint(&mut self, mut v: u64) {
        loop {
            let b = (v & 0x7F) as u8;
            v >>= 7;
            if v == 0 {
                self.0.push(b);
                break;
            }
            self.0.push(b | 0x80);
        }
    }
    fn tag(&mut self, field: u64, wire: u64) -> &mut Self {
        self.varint(field << 3 | wire);
        self
    }
    fn fixed32(&mut self, field: u64, v: u32) -> &mut Self {
        self.tag(field, 5).0.extend_from_slice(&v.to_le_bytes());
        self
    }
    fn double(&mut self, field: u64, v: f64) -> &mut Self {
        self.tag(field, 1).0.extend_from_slice(&v.to_le_bytes());
        self
    }
    fn bytes(&mut self, field: u64, b: &[u8]) -> &mut Self {
        self.tag(field, 2).varint(b.len() as u64);
        self.0.extend_from_slice(b);
        self
    }
    fn time(&mut self, field: u64, ns: u64) -> &mut Self {
        let mut t = Pb::default();
        t.tag(1, 0).varint(ns / 1_000_000_000);
        t.tag(2, 0).varint(ns % 1_000_000_000);
        self.bytes(field, &t.0)
    }
}

struct BagWriter {
    w: mcap::Writer<std::io::BufWriter<std::fs::File>>,
    channels: BTreeMap<String, u16>,
}

impl BagWriter {
    fn new(path: &Path, summary: bool, chunks: bool) -> Self {
        let w = mcap::WriteOptions::new()
            .use_chunks(chunks)
            .emit_summary_records(summary)
            .emit_summary_offsets(summary)
            .emit_statistics(summary)
            .emit_chunk_indexes(summary)
            .emit_message_indexes(summary)
            .create(std::io::BufWriter::new(
                std::fs::File::create(path).unwrap(),
            ))
            .unwrap();
        Self {
            w,
            channels: BTreeMap::new(),
        }
    }

    fn channel(&mut self, topic: &str, schema: &str, schema_enc: &str, msg_enc: &str) {
        let s = self.w.add_schema(schema, schema_enc, b"").unwrap();
        let c = self
            .w
            .add_channel(s, topic, msg_enc, &BTreeMap::new())
            .unwrap();
        self.channels.insert(topic.into(), c);
    }

    fn write(&mut self, topic: &str, log_time: u64, data: &[u8]) {
        let header = mcap::records::MessageHeader {
            channel_id: self.channels[topic],
            sequence: 0,
            log_time,
            publish_time: log_time,
        };
        self.w.write_to_known_channel(&header, data).unwrap();
    }

    fn finish(mut self) {
        self.w.finish().unwrap();
    }
}

fn kitti_png(i: usize) -> (Vec<u8>, FrameImage) {
    let p = shared_data(&format!("kitti/00-first100/image_0/{i:06}.png"));
    (std::fs::read(&p).unwrap(), FrameImage::open(&p).unwrap())
}

fn ros_header(ns: u64, frame: &str) -> ros2::Header {
    ros2::Header {
        stamp: ros2::Time::from_nanos(ns as i64).unwrap(),
        frame_id: frame.into(),
    }
}

fn camera_info(ns: u64) -> Vec<u8> {
    ros2::CameraInfo {
        header: ros_header(ns, "cam"),
        height: 376,
        width: 1241,
        distortion_model: "plumb_bob".into(),
        d: vec![0.0; 5],
        k: [
            718.856, 0.0, 607.1928, 0.0, 718.856, 185.2157, 0.0, 0.0, 1.0,
        ],
        r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: [0.0; 12],
        ..Default::default()
    }
    .encode()
}

#[test]
fn compressed_ros_images_without_summary_or_chunks() {
    // CompressedImage (the KITTI PNG files as they are) on a namespaced topic, two CameraInfo
    // topics (the matching namespace wins), ground truth 5 ms after each image, and a bag with
    // neither chunks nor summary.
    let dir = tempdir();
    let path = dir.path().join("compressed.mcap");
    let mut b = BagWriter::new(&path, false, false);
    b.channel(
        "/other/camera_info",
        "sensor_msgs/msg/CameraInfo",
        "ros2msg",
        "cdr",
    );
    b.channel(
        "/cam/image_raw/compressed",
        "sensor_msgs/msg/CompressedImage",
        "ros2msg",
        "cdr",
    );
    b.channel(
        "/cam/camera_info",
        "sensor_msgs/msg/CameraInfo",
        "ros2msg",
        "cdr",
    );
    b.channel(
        "/gt/pose",
        "geometry_msgs/msg/PoseStamped",
        "ros2msg",
        "cdr",
    );
    let gt = kitti_ground_truth();
    let mut other = ros2::CameraInfo::decode(&camera_info(0)).unwrap();
    other.k[0] = 100.0;
    b.write("/other/camera_info", 0, &other.encode());
    for i in 0..4 {
        let ns = 1_000_000_000 + 100_000_000 * i as u64;
        let (png, _) = kitti_png(i);
        let msg = ros2::CompressedImage {
            header: ros_header(ns, "cam"),
            format: "mono8; png compressed".into(),
            data: &png,
        };
        b.write("/cam/image_raw/compressed", ns, &msg.encode());
        b.write("/cam/camera_info", ns, &camera_info(ns));
        // Frame 2's pose is 20 ms off: beyond the 10 ms tolerance.
        let dt = if i == 2 { 20_000_000 } else { 5_000_000 };
        let pose = ros2::PoseStamped {
            header: ros_header(ns + dt, "world"),
            pose: ros2::Pose::from_se3(&gt.poses()[i]),
        };
        b.write("/gt/pose", ns + dt, &pose.encode());
    }
    b.finish();
    let src = McapSource::open(&path, None).unwrap();
    assert_eq!(src.image_topic(), "/cam/image_raw/compressed");
    assert_eq!(src.camera_info_topic(), Some("/cam/camera_info"));
    assert_eq!(src.intrinsics().fx, 718.856);
    assert_eq!(src.len_hint(), None);
    let frames: Vec<_> = src.collect::<Result<_, _>>().unwrap();
    assert_eq!(frames.len(), 4);
    for (i, f) in frames.iter().enumerate() {
        assert_eq!(f.image, kitti_png(i).1);
        assert!((f.timestamp - (1.0 + 0.1 * i as f64)).abs() < 1e-9);
        match (i, f.world_from_cam) {
            (2, None) => {}
            (2, Some(_)) => panic!("pose 20 ms away attached"),
            (_, Some(p)) => assert_pose_close(&p, &gt.poses()[i], 1e-12, "gt"),
            (_, None) => panic!("frame {i} lacks its pose"),
        }
    }
    // With a 25 ms tolerance frame 2 gets its pose; with ground truth off, none does.
    let opts = McapOptions {
        ground_truth_tolerance: 0.025,
        ..McapOptions::default()
    };
    let f: Vec<_> = McapSource::open_with(&path, &opts)
        .unwrap()
        .map(|f| f.unwrap())
        .collect();
    assert!(f.iter().all(|f| f.world_from_cam.is_some()));
    let opts = McapOptions {
        ground_truth: GroundTruthTopic::None,
        ..McapOptions::default()
    };
    let f: Vec<_> = McapSource::open_with(&path, &opts)
        .unwrap()
        .map(|f| f.unwrap())
        .collect();
    assert!(f.iter().all(|f| f.world_from_cam.is_none()));
    // Picking the other calibration explicitly gives its K.
    let opts = McapOptions {
        camera_info_topic: Some("/other/camera_info".into()),
        ..McapOptions::default()
    };
    assert_eq!(
        McapSource::open_with(&path, &opts).unwrap().intrinsics().fx,
        100.0
    );
}

#[test]
fn big_endian_bgr_images_with_row_padding_and_a_bad_message() {
    // sensor_msgs/Image written as CDR_BE by hand, bgr8 with 3 padding bytes per row; the
    // third message has an unknown encoding: an error at its offset, then the stream goes on.
    let dir = tempdir();
    let path = dir.path().join("bgr.mcap");
    let mut b = BagWriter::new(&path, true, true);
    b.channel("/c/image", "sensor_msgs/msg/Image", "ros2msg", "cdr");
    b.channel(
        "/c/camera_info",
        "sensor_msgs/msg/CameraInfo",
        "ros2msg",
        "cdr",
    );
    let (w, h, step) = (5u32, 3u32, 18u32);
    let mut info = ros2::CameraInfo::decode(&camera_info(0)).unwrap();
    (info.width, info.height) = (w, h);
    b.write("/c/camera_info", 0, &info.encode());
    for i in 0..4u8 {
        let mut data = Vec::new();
        for y in 0..h {
            for x in 0..w {
                data.extend_from_slice(&[i, y as u8, x as u8]); // b, g, r
            }
            data.extend_from_slice(&[0xEE; 3]);
        }
        let mut c = flowloop::formats::cdr::CdrWriter::new(true);
        c.i32(2).u32(u32::from(i)).string("c").u32(h).u32(w);
        c.string(if i == 2 { "nv12" } else { "bgr8" })
            .u8(0)
            .u32(step)
            .bytes(&data);
        b.write("/c/image", 2_000_000_000 + u64::from(i), &c.finish());
    }
    b.finish();
    let items: Vec<_> = McapSource::open(&path, None).unwrap().collect();
    assert_eq!(items.len(), 4);
    for (i, item) in items.iter().enumerate() {
        if i == 2 {
            let e = item.as_ref().unwrap_err().to_string();
            assert!(
                e.contains("nv12") && e.contains("/c/image") && e.contains("at byte"),
                "{e}"
            );
            continue;
        }
        let f = item.as_ref().unwrap();
        assert_eq!(f.index.get(), i);
        let FrameImage::Rgb(img) = &f.image else {
            panic!("expected rgb")
        };
        assert_eq!(img.dimensions(), (w, h));
        assert_eq!(img.get_pixel(4, 2).0, [4, 2, i as u8]);
        assert_eq!(img.get_pixel(0, 1).0, [0, 1, i as u8]);
        assert!((f.timestamp - (2.0 + f64::from(i as u8) * 1e-9)).abs() < 1e-12);
    }
    // A calibration topic that is not there is named in the error, with the ones that are.
    let opts = McapOptions {
        camera_info_topic: Some("/nope".into()),
        ..McapOptions::default()
    };
    let e = McapSource::open_with(&path, &opts).unwrap_err().to_string();
    assert!(
        e.contains("no calibration topic /nope") && e.contains("/c/camera_info"),
        "{e}"
    );
    // Intrinsics given by the caller replace the bag's calibration.
    let k = PinholeIntrinsics::new(10.0, 11.0, 2.0, 1.0, w, h).unwrap();
    let opts = McapOptions {
        intrinsics: Some(k),
        ..McapOptions::default()
    };
    let src = McapSource::open_with(&path, &opts).unwrap();
    assert_eq!(src.camera_info_topic(), None);
    let f = src.into_iter().next().unwrap().unwrap();
    assert_eq!(f.intrinsics, k);
}

#[test]
fn foxglove_json_and_protobuf_images() {
    let dir = tempdir();
    let gt = kitti_ground_truth();
    for enc in ["json", "protobuf"] {
        let path = dir.path().join(format!("fox_{enc}.mcap"));
        let mut b = BagWriter::new(&path, true, true);
        let schema_enc = if enc == "json" {
            "jsonschema"
        } else {
            "protobuf"
        };
        b.channel("/cam/raw", "foxglove.RawImage", schema_enc, enc);
        b.channel("/cam/png", "foxglove.CompressedImage", schema_enc, enc);
        b.channel(
            "/cam/calibration",
            "foxglove.CameraCalibration",
            schema_enc,
            enc,
        );
        b.channel("/ground_truth", "foxglove.PoseInFrame", schema_enc, enc);
        let k = [
            718.856, 0.0, 607.1928, 0.0, 718.856, 185.2157, 0.0, 0.0, 1.0,
        ];
        for i in 0..3 {
            let ns = 500_000_000 * i as u64;
            let (png, img) = kitti_png(i);
            let FrameImage::Gray(g) = &img else { panic!() };
            let pose = flowloop::formats::ros2::Pose::from_se3(&gt.poses()[i]);
            let (raw, comp, cal, gtm) = if enc == "json" {
                let t = format!(
                    r#"{{"sec":{},"nsec":{}}}"#,
                    ns / 1_000_000_000,
                    ns % 1_000_000_000
                );
                (
                    format!(
                        r#"{{"timestamp":{t},"frame_id":"cam","width":1241,"height":376,"encoding":"mono8","step":1241,"data":"{}"}}"#,
                        base64(g.as_raw())
                    )
                    .into_bytes(),
                    format!(r#"{{"timestamp":{t},"format":"png","data":"{}"}}"#, base64(&png))
                        .into_bytes(),
                    format!(
                        r#"{{"timestamp":{t},"width":1241,"height":376,"distortion_model":"plumb_bob","D":[0,0,0,0,0],"K":{k:?}}}"#
                    )
                    .into_bytes(),
                    format!(
                        r#"{{"timestamp":{t},"frame_id":"world","pose":{{"position":{{"x":{:?},"y":{:?},"z":{:?}}},"orientation":{{"x":{:?},"y":{:?},"z":{:?},"w":{:?}}}}}}}"#,
                        pose.position[0], pose.position[1], pose.position[2],
                        pose.orientation[0], pose.orientation[1], pose.orientation[2], pose.orientation[3]
                    )
                    .into_bytes(),
                )
            } else {
                let mut raw = Pb::default();
                raw.time(1, ns)
                    .bytes(7, b"cam")
                    .fixed32(2, 1241)
                    .fixed32(3, 376)
                    .bytes(4, b"mono8")
                    .fixed32(5, 1241)
                    .bytes(6, g.as_raw());
                let mut comp = Pb::default();
                comp.time(1, ns).bytes(2, &png).bytes(3, b"png");
                let mut cal = Pb::default();
                cal.time(1, ns)
                    .fixed32(2, 1241)
                    .fixed32(3, 376)
                    .bytes(4, b"plumb_bob");
                let packed: Vec<u8> = k.iter().flat_map(|v: &f64| v.to_le_bytes()).collect();
                cal.bytes(6, &packed);
                let (mut pos, mut ori, mut p) = (Pb::default(), Pb::default(), Pb::default());
                for (j, v) in pose.position.iter().enumerate() {
                    pos.double(j as u64 + 1, *v);
                }
                for (j, v) in pose.orientation.iter().enumerate() {
                    ori.double(j as u64 + 1, *v);
                }
                p.bytes(1, &pos.0).bytes(2, &ori.0);
                let mut gtm = Pb::default();
                gtm.time(1, ns).bytes(2, b"world").bytes(3, &p.0);
                (raw.0, comp.0, cal.0, gtm.0)
            };
            b.write("/cam/raw", ns, &raw);
            b.write("/cam/png", ns, &comp);
            b.write("/cam/calibration", ns, &cal);
            b.write("/ground_truth", ns, &gtm);
        }
        b.finish();
        for topic in ["/cam/raw", "/cam/png"] {
            let src = McapSource::open(&path, Some(topic)).unwrap();
            assert_eq!(src.camera_info_topic(), Some("/cam/calibration"), "{enc}");
            assert_eq!(
                src.intrinsics(),
                PinholeIntrinsics::new(718.856, 718.856, 607.1928, 185.2157, 1241, 376).unwrap()
            );
            let frames: Vec<_> = src.collect::<Result<_, _>>().unwrap();
            assert_eq!(frames.len(), 3, "{enc} {topic}");
            for (i, f) in frames.iter().enumerate() {
                assert_eq!(f.image, kitti_png(i).1, "{enc} {topic} frame {i}");
                assert!((f.timestamp - 0.5 * i as f64).abs() < 1e-12);
                let p = f.world_from_cam.expect("pose");
                assert_pose_close(&p, &gt.poses()[i], 1e-12, enc);
            }
        }
        assert_eq!(read_pose_topic(&path, "/ground_truth").unwrap().len(), 3);
    }
}

/// Opens a bag written by [`McapResultWriter`] with the Python `mcap` reader and
/// `mcap-ros2-support`'s decoder, and compares the decoded poses with what was written.
/// Needs `FLOWLOOP_PYTHON` = a Python with `pip install mcap mcap-ros2-support`.
#[test]
#[ignore = "needs FLOWLOOP_PYTHON with the mcap and mcap-ros2-support packages"]
fn python_mcap_ros2_decodes_the_written_bag() {
    let python = std::env::var("FLOWLOOP_PYTHON")
        .expect("set FLOWLOOP_PYTHON to a python with mcap and mcap-ros2-support");
    let gt = kitti_ground_truth();
    let dir = tempdir();
    let path: PathBuf = dir.path().join("result.mcap");
    let mut w = McapResultWriter::create(&path, McapWriterOptions::default()).unwrap();
    for (t, p) in gt.iter() {
        w.write_pose(t, p).unwrap();
    }
    w.write_path(gt.stamps()[99], &gt).unwrap();
    w.write_loop_closure(&loop_event(0)).unwrap();
    w.finish().unwrap();
    let script = r#"
import sys
from mcap_ros2.reader import read_ros2_messages
rows = []
for m in read_ros2_messages(sys.argv[1]):
    r = m.ros_msg
    if m.channel.topic == "/flowloop/pose":
        p, q = r.pose.position, r.pose.orientation
        rows.append("pose %d %d %s %.17g %.17g %.17g %.17g %.17g %.17g %.17g" % (
            r.header.stamp.sec, r.header.stamp.nanosec, r.header.frame_id,
            p.x, p.y, p.z, q.x, q.y, q.z, q.w))
    elif m.channel.topic == "/flowloop/path":
        rows.append("path %d" % len(r.poses))
    else:
        rows.append("loop %d %d %.17g %d" % (r.query_frame, r.match_frame, r.scale, r.inliers))
print("\n".join(rows))
"#;
    let out = std::process::Command::new(python)
        .args(["-c", script])
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    let poses: Vec<&str> = text.lines().filter(|l| l.starts_with("pose ")).collect();
    assert_eq!(poses.len(), 100);
    for ((t, p), line) in gt.iter().zip(poses) {
        let f: Vec<&str> = line.split_whitespace().collect();
        assert_eq!(f[3], "world");
        let stamp: f64 = f[1].parse::<f64>().unwrap() + f[2].parse::<f64>().unwrap() * 1e-9;
        assert!((stamp - t).abs() < 1e-9);
        let v: Vec<f64> = f[4..].iter().map(|s| s.parse().unwrap()).collect();
        let q = p.rotation.quaternion();
        let want = [
            p.translation.x,
            p.translation.y,
            p.translation.z,
            q.i,
            q.j,
            q.k,
            q.w,
        ];
        for (a, b) in v.iter().zip(want) {
            assert!((a - b).abs() < 1e-9, "{line}");
        }
    }
    assert!(text.lines().any(|l| l == "path 100"), "{text}");
    assert!(text.lines().any(|l| l == "loop 90 3 1.5 120"), "{text}");
}

/// A Foxglove protobuf bag written by the reference Python stack (`mcap-protobuf-support`'s
/// writer with `foxglove-schemas-protobuf`'s generated classes, so nothing hand-encoded) reads
/// back as the KITTI frames. Needs `FLOWLOOP_PYTHON` = a Python with
/// `pip install mcap mcap-protobuf-support foxglove-schemas-protobuf pillow numpy`.
#[test]
#[ignore = "needs FLOWLOOP_PYTHON with mcap-protobuf-support and foxglove-schemas-protobuf"]
fn python_foxglove_protobuf_bag_reads_as_the_kitti_frames() {
    let python = std::env::var("FLOWLOOP_PYTHON")
        .expect("set FLOWLOOP_PYTHON to a python with mcap-protobuf-support");
    let dir = tempdir();
    let path = dir.path().join("foxglove_pb.mcap");
    let script = r#"
import sys, numpy as np
from PIL import Image
from mcap_protobuf.writer import Writer
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
out, kitti = sys.argv[1], sys.argv[2]
poses = [list(map(float, l.split())) for l in open(kitti + "/poses.txt")][:3]
with open(out, "wb") as f:
    w = Writer(f)
    for i in range(3):
        ns = 250_000_000 * i
        png = open(f"{kitti}/image_0/{i:06d}.png", "rb").read()
        px = np.asarray(Image.open(f"{kitti}/image_0/{i:06d}.png"))
        h, wd = px.shape
        m = RawImage(frame_id="cam", width=wd, height=h, encoding="mono8", step=wd, data=px.tobytes())
        m.timestamp.FromNanoseconds(ns)
        w.write_message("/camera/image", m, log_time=ns, publish_time=ns)
        c = CompressedImage(frame_id="cam", format="png", data=png)
        c.timestamp.FromNanoseconds(ns)
        w.write_message("/camera/image/compressed", c, log_time=ns, publish_time=ns)
        k = CameraCalibration(frame_id="cam", width=wd, height=h, distortion_model="plumb_bob",
            D=[0.0] * 5, K=[718.856, 0, 607.1928, 0, 718.856, 185.2157, 0, 0, 1])
        k.timestamp.FromNanoseconds(ns)
        w.write_message("/camera/calibration", k, log_time=ns, publish_time=ns)
        p = PoseInFrame(frame_id="world")
        p.timestamp.FromNanoseconds(ns)
        r = np.array(poses[i]).reshape(3, 4)
        p.pose.position.x, p.pose.position.y, p.pose.position.z = r[:, 3]
        # Rotation matrix to quaternion (the matrix is a rotation to ~2e-7; trace is large here).
        R = r[:, :3]
        qw = np.sqrt(max(0.0, 1 + R.trace())) / 2
        p.pose.orientation.w = qw
        p.pose.orientation.x = (R[2, 1] - R[1, 2]) / (4 * qw)
        p.pose.orientation.y = (R[0, 2] - R[2, 0]) / (4 * qw)
        p.pose.orientation.z = (R[1, 0] - R[0, 1]) / (4 * qw)
        w.write_message("/ground_truth/pose", p, log_time=ns, publish_time=ns)
    w.finish()
"#;
    let kitti = shared_data("kitti/00-first100");
    let out = std::process::Command::new(python)
        .args(["-c", script])
        .arg(&path)
        .arg(&kitti)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let info = McapInfo::read(&path).unwrap();
    assert!(
        info.topics
            .iter()
            .all(|t| t.message_encoding == "protobuf" && t.message_count == 3)
    );
    let gt = kitti_ground_truth();
    for topic in ["/camera/image", "/camera/image/compressed"] {
        let src = McapSource::open(&path, Some(topic)).unwrap();
        assert_eq!(src.camera_info_topic(), Some("/camera/calibration"));
        assert_eq!(src.ground_truth_topic(), Some("/ground_truth/pose"));
        assert_eq!(src.intrinsics().cx, 607.1928);
        let frames: Vec<_> = src.collect::<Result<_, _>>().unwrap();
        assert_eq!(frames.len(), 3);
        for (i, f) in frames.iter().enumerate() {
            assert_eq!(f.image, kitti_png(i).1, "{topic} frame {i}");
            assert!((f.timestamp - 0.25 * i as f64).abs() < 1e-12);
            assert_pose_close(&f.world_from_cam.unwrap(), &gt.poses()[i], 1e-6, topic);
        }
    }
}

fn vm_hwm_kib() -> u64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap();
    let line = s.lines().find(|l| l.starts_with("VmHWM:")).unwrap();
    line.split_whitespace().nth(1).unwrap().parse().unwrap()
}

/// Streams a 300-frame bag (about 140 MB of pixels, 300 chunks) and checks that the peak
/// resident memory grows by far less than the file: one chunk plus a few frames are held.
/// Linux only (reads and resets the peak with /proc/self/{status,clear_refs}).
#[test]
#[ignore = "writes a ~100 MB bag; run with --ignored --test-threads=1"]
fn streaming_a_large_bag_keeps_memory_bounded() {
    let dir = tempdir();
    let path = dir.path().join("big.mcap");
    {
        let mut b = BagWriter::new(&path, true, true);
        b.channel("/cam/image_raw", "sensor_msgs/msg/Image", "ros2msg", "cdr");
        b.channel(
            "/cam/camera_info",
            "sensor_msgs/msg/CameraInfo",
            "ros2msg",
            "cdr",
        );
        let frames: Vec<_> = (0..10).map(|i| kitti_png(i).1.to_gray()).collect();
        for i in 0..300usize {
            let ns = 100_000_000 * i as u64;
            let g = &frames[i % 10];
            let msg = ros2::Image {
                header: ros_header(ns, "cam"),
                height: 376,
                width: 1241,
                encoding: "mono8".into(),
                is_bigendian: false,
                step: 1241,
                data: g.as_raw(),
            };
            b.write("/cam/image_raw", ns, &msg.encode());
            b.write("/cam/camera_info", ns, &camera_info(ns));
        }
        b.finish();
    }
    let size = std::fs::metadata(&path).unwrap().len();
    assert!(size > 60_000_000, "bag is {size} bytes");
    std::fs::write("/proc/self/clear_refs", "5").unwrap();
    let before = vm_hwm_kib();
    let mut n = 0;
    for f in McapSource::open(&path, None).unwrap() {
        let f = f.unwrap();
        assert_eq!(f.image.width(), 1241);
        n += 1;
    }
    assert_eq!(n, 300);
    let grown_mib = (vm_hwm_kib().saturating_sub(before)) as f64 / 1024.0;
    eprintln!(
        "bag {:.1} MB, peak RSS grew by {grown_mib:.1} MiB while streaming it",
        size as f64 / 1e6
    );
    assert!(
        grown_mib < 40.0,
        "peak RSS grew by {grown_mib} MiB for a {size}-byte bag"
    );
}
