//! Reliability of the command-line tool and its readers: a first run in an empty folder, strict
//! configuration files, degenerate runs, g2o files other solvers accept, and outputs that
//! survive an interrupted or killed run.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use flowloop::formats::read_kitti_poses;
use flowloop::geometry::{Se3, Trajectory, Vec3};
use flowloop::pipeline::{FrameIndex, SlamConfig, SlamResult, evaluate_run};
use flowloop::pose_graph::{
    G2oGraph, InitMethod, SolverParams, Weighting, optimize_g2o, read_g2o, read_g2o_with_report,
};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn flowloop(dir: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_flowloop"))
        .current_dir(dir)
        .args(args)
        .output()
        .expect("run flowloop")
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

fn assert_ok(out: &Output, what: &str) {
    assert!(
        out.status.success(),
        "{what} failed ({}):\nstdout: {}\nstderr: {}",
        out.status,
        text(&out.stdout),
        text(&out.stderr)
    );
}

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// The README's main command, shortened (20 frames at 160x120), with every writer of `run`
/// pointed into folders that do not exist yet, in an empty working directory; then `synth`,
/// `eval --plot` and `pgo --out` into missing folders too.
#[test]
fn readme_main_command_runs_in_an_empty_folder() {
    let dir = common::tempdir();
    let mut args = vec![
        "run",
        "synth",
        "--frames",
        "20",
        "--width",
        "160",
        "--height",
        "120",
        "--eval",
        "--out",
        "out/x.txt",
        "--g2o",
        "out/graph/x.g2o",
    ];
    if cfg!(feature = "rerun") {
        args.extend(["--rrd", "out/x.rrd"]);
    }
    if cfg!(feature = "mcap") {
        args.extend(["--mcap-out", "out/bag/x.mcap"]);
    }
    let out = flowloop(dir.path(), &args);
    assert_ok(&out, "run synth");
    let stdout = text(&out.stdout);
    assert!(stdout.contains("20 frames in"), "{stdout}");
    assert!(stdout.contains("ATE"), "{stdout}");
    let poses = read_kitti_poses(&dir.path().join("out/x.txt")).unwrap();
    assert_eq!(poses.len(), 20);
    let G2oGraph::Se3(graph) = read_g2o(&dir.path().join("out/graph/x.g2o")).unwrap() else {
        panic!("the keyframe graph is not SE(3)");
    };
    assert!(graph.num_nodes() >= 1);
    if cfg!(feature = "rerun") {
        let rrd = std::fs::metadata(dir.path().join("out/x.rrd")).unwrap();
        assert!(rrd.len() > 1000, "recording of {} bytes", rrd.len());
    }
    #[cfg(feature = "mcap")]
    {
        let t =
            flowloop::input::read_pose_topic(&dir.path().join("out/bag/x.mcap"), "/flowloop/pose")
                .unwrap();
        assert_eq!(t.len(), 20);
    }

    let out = flowloop(
        dir.path(),
        &[
            "synth", "--out", "a/b/seq", "--frames", "2", "--width", "48", "--height", "32",
        ],
    );
    assert_ok(&out, "synth");
    assert_eq!(
        flowloop::formats::read_tartanair_poses(&dir.path().join("a/b/seq/pose_left.txt"))
            .unwrap()
            .len(),
        2
    );
    let out = flowloop(
        dir.path(),
        &[
            "eval",
            "--gt",
            "out/x.txt",
            "--est",
            "out/x.txt",
            "--plot",
            "plots/p/ape.png",
        ],
    );
    assert_ok(&out, "eval --plot");
    assert!(dir.path().join("plots/p/ape.png").is_file());
    let g2o = fixture("indefinite_coupling.g2o");
    let out = flowloop(
        dir.path(),
        &["pgo", g2o.to_str().unwrap(), "--out", "graphs/o/opt.g2o"],
    );
    assert_ok(&out, "pgo --out");
    assert_eq!(
        read_g2o(&dir.path().join("graphs/o/opt.g2o"))
            .unwrap()
            .num_nodes(),
        8
    );
}

/// A key typo at every level of the configuration is an error naming the key and the file.
#[test]
fn an_unknown_configuration_key_names_the_key_and_the_file() {
    let dir = common::tempdir();
    let mut cases = vec![
        ("odometri = \"geometric\"\n", "odometri"),
        ("[keyframes]\nmin_parallax = 10.0\n", "min_parallax"),
        ("[geometric]\nmax_feature = 100\n", "max_feature"),
        ("[loop_closer]\ncandidate = 3\n", "candidate"),
        ("[loop_closer.verify]\norb_keypoint = 100\n", "orb_keypoint"),
        ("[keyframe]\nmin_parallax_px = 10.0\n", "keyframe"),
    ];
    if cfg!(feature = "learned") {
        cases.push((
            "odometry = \"learned\"\n[learned]\ninput_sise = [64, 48]\n",
            "input_sise",
        ));
    }
    for (i, (toml, key)) in cases.iter().enumerate() {
        let path = dir.path().join(format!("typo{i}.toml"));
        std::fs::write(&path, toml).unwrap();
        let e = SlamConfig::from_toml_file(&path).unwrap_err().to_string();
        assert!(
            e.contains(&format!("typo{i}.toml")) && e.contains(&format!("unknown field `{key}`")),
            "{key}: {e}"
        );
    }
    // The same through the command line, before any frame is processed.
    let out = flowloop(
        dir.path(),
        &[
            "run",
            "synth",
            "--frames",
            "3",
            "--width",
            "64",
            "--height",
            "48",
            "--config",
            "typo1.toml",
        ],
    );
    assert!(!out.status.success());
    let stderr = text(&out.stderr);
    assert!(
        stderr.contains("typo1.toml")
            && stderr.contains("min_parallax")
            && !stderr.contains("panicked"),
        "{stderr}"
    );
    // What the configuration writes, it reads back.
    let written = toml::to_string(&SlamConfig::default()).unwrap();
    let path = dir.path().join("all.toml");
    std::fs::write(&path, &written).unwrap();
    let back = SlamConfig::from_toml_file(&path).unwrap();
    assert_eq!(toml::to_string(&back).unwrap(), written);
}

/// A run whose odometry held the first pose: Sim(3) alignment is impossible, so `evaluate_run`
/// reports the unaligned errors with the reason, and the result says what happened.
#[test]
fn a_run_held_at_the_first_pose_is_evaluated_unaligned() {
    let mut gt = Trajectory::new();
    let mut held = Trajectory::new();
    for i in 0..10 {
        let t = f64::from(i) * 0.1;
        gt.push(
            t,
            Se3::from_translation(Vec3::new(f64::from(i), 0.5 * f64::from(i), 0.0)),
        );
        held.push(t, Se3::identity());
    }
    let result = SlamResult {
        trajectory: held.clone(),
        odometry_trajectory: held,
        ground_truth: Some(gt),
        frame_indices: (0..10).map(FrameIndex).collect(),
        keyframes: vec![FrameIndex(0)],
        keyframe_poses: vec![flowloop::geometry::Sim3::identity()],
        edges: Vec::new(),
        loop_closures: Vec::new(),
        rejected_candidates: Vec::new(),
        rejected_edges: Vec::new(),
        odometry_held: 9,
        odometry_lost: 0,
        odometry_stage_ms: Vec::new(),
        place_ms: Vec::new(),
        graph_ms: Vec::new(),
        frame_ms: Vec::new(),
    };
    let ev = evaluate_run(&result).unwrap().unwrap();
    assert_eq!(ev.alignment, flowloop::eval::Alignment::None);
    assert!(
        ev.sim3_failure.as_deref().unwrap().contains("rank"),
        "{:?}",
        ev.sim3_failure
    );
    // Unaligned: the error of frame i is |(i, i/2, 0)| = i * sqrt(1.25).
    let want = (1.25 * (0..10).map(|i| f64::from(i * i)).sum::<f64>() / 10.0).sqrt();
    for e in [&ev.odometry, &ev.corrected] {
        let flowloop::eval::MetricResult::Errors(s) = &e.result else {
            panic!("not an error series");
        };
        assert!(
            (s.stats.rmse - want).abs() < 1e-12,
            "{} vs {want}",
            s.stats.rmse
        );
    }
    let w = result.odometry_warning().unwrap();
    assert!(
        w.contains("odometry lost") && w.contains("9 of 9 frames"),
        "{w}"
    );
}

/// `flowloop run` reads its source ahead when the odometry uses it (the flow-guided backend's
/// network starts on the next frames while the current one is tracked). A corrupt image two
/// frames ahead still fails the run at its own turn, naming the file, after the frames before
/// it were processed and written: the same as the geometric backend, which reads nothing ahead.
#[test]
fn a_corrupt_frame_read_ahead_fails_at_its_turn_and_keeps_the_frames_before_it() {
    let src = common::shared_data("kitti/00-first100");
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("seq");
    std::fs::create_dir_all(seq.join("image_0")).unwrap();
    for i in 0..8 {
        let name = format!("image_0/{i:06}.png");
        std::fs::copy(src.join(&name), seq.join(&name)).unwrap();
    }
    for f in ["calib.txt", "times.txt", "poses.txt"] {
        std::fs::copy(src.join(f), seq.join(f)).unwrap();
    }
    let bad = seq.join("image_0/000005.png");
    let bytes = std::fs::read(&bad).unwrap();
    std::fs::write(&bad, &bytes[..bytes.len() / 3]).unwrap();
    std::fs::write(
        dir.path().join("learned.toml"),
        "[learned]\ninput_size = [320, 96]\nworkers = 2\n",
    )
    .unwrap();
    for (odometry, config) in [("geometric", None), ("learned", Some("learned.toml"))] {
        let out_file = format!("{odometry}.txt");
        let mut args = vec![
            "run",
            "kitti",
            "seq",
            "--odometry",
            odometry,
            "--loop-closure",
            "none",
            "--out",
            &out_file,
        ];
        if let Some(c) = config {
            args.extend(["--config", c]);
        }
        let out = flowloop(dir.path(), &args);
        let err = text(&out.stderr);
        assert!(!out.status.success(), "{odometry}: {err}");
        assert!(err.contains("000005.png"), "{odometry}: {err}");
        let poses = read_kitti_poses(&dir.path().join(&out_file)).unwrap();
        assert_eq!(poses.len(), 5, "{odometry}: frames 0-4 are kept");
    }
}

/// The degenerate command (3.9 m per frame at 320x240, beyond what the LK pyramid
/// reaches on many frames): it must not abort in Umeyama, must say on how many frames the
/// tracking was lost, and must not end with a constant trajectory. Before the odometry restarted
/// on lost frames it held the first pose on 99 of 100 frames (Sim(3) alignment impossible,
/// unaligned error 86.2 m); now the odometry-only Sim(3) ATE is 35.7 m over the 389.7 m route.
#[test]
fn degenerate_synthetic_run_reports_in_the_users_terms() {
    let dir = common::tempdir();
    let out = flowloop(
        dir.path(),
        &[
            "run",
            "synth",
            "--frames",
            "100",
            "--width",
            "320",
            "--height",
            "240",
            "--seed",
            "4",
            "--eval",
            "--out",
            "out/t.txt",
        ],
    );
    assert_ok(&out, "degenerate run");
    let (stdout, stderr) = (text(&out.stdout), text(&out.stderr));
    assert!(stdout.contains("100 frames in"), "{stdout}");
    assert!(stdout.contains("ATE"), "{stdout}\n{stderr}");
    assert!(
        !stderr.contains("Umeyama alignment is not possible"),
        "{stderr}"
    );
    assert!(stdout.contains("odometry: tracking lost on "), "{stdout}");
    // Sim(3) ATE of the odometry below 20 % of the 389.7 m route (measured: 9.2 %).
    let ate: f64 = stdout
        .split("odometry only ")
        .nth(1)
        .and_then(|r| r.split(" m").next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no Sim(3) ATE in {stdout}"));
    assert!(ate < 0.2 * 389.7, "odometry-only ATE {ate} m");
    assert_eq!(
        read_kitti_poses(&dir.path().join("out/t.txt"))
            .unwrap()
            .len(),
        100
    );
}

/// SE-Sync's `cubicle.g2o` property: an edge whose full 6x6 information is indefinite while its
/// translation and rotation blocks are positive definite. It is read with the coupling dropped
/// and a warning, and reaches the same SE-Sync objective as the file with only those blocks.
#[test]
fn g2o_with_indefinite_coupling_solves_like_its_diagonal_blocks() {
    let path = fixture("indefinite_coupling.g2o");
    let (coupled, report) = read_g2o_with_report(&path).unwrap();
    assert_eq!(report.coupling_dropped, vec![20, 21]);
    let w = report.warning().unwrap();
    assert!(
        w.contains("indefinite_coupling.g2o:20:") && w.contains(" 2 edge"),
        "{w}"
    );

    let dir = common::tempdir();
    let blocks = dir.path().join("blocks.g2o");
    let src = std::fs::read_to_string(&path).unwrap();
    assert_eq!(src.matches(" 50.0 ").count(), 6);
    std::fs::write(&blocks, src.replace(" 50.0 ", " 0.0 ")).unwrap();
    let (diagonal, clean) = read_g2o_with_report(&blocks).unwrap();
    assert!(clean.coupling_dropped.is_empty() && clean.warning().is_none());

    for weighting in [Weighting::Isotropic, Weighting::FullInformation] {
        let params = SolverParams {
            weighting,
            ..SolverParams::default()
        };
        let (mut a, mut b) = (coupled.clone(), diagonal.clone());
        let sa = optimize_g2o(&mut a, InitMethod::Chordal, &params).unwrap();
        let sb = optimize_g2o(&mut b, InitMethod::Chordal, &params).unwrap();
        assert!(sa.final_objective.is_finite() && sa.final_objective > 0.0);
        assert!(sa.final_objective <= sa.initial_objective + 1e-12);
        assert!(
            (sa.final_objective - sb.final_objective).abs() <= 1e-9 * sb.final_objective,
            "{weighting:?}: {} vs {}",
            sa.final_objective,
            sb.final_objective
        );
    }

    // The command line solves it, warns once with file, line and count, and prints the same
    // objective as for the blocks alone.
    let objective = |out: &Output| {
        text(&out.stdout)
            .lines()
            .find_map(|l| l.strip_prefix("final_objective"))
            .map(|v| v.trim().parse::<f64>().unwrap())
            .unwrap()
    };
    let a = flowloop(dir.path(), &["pgo", path.to_str().unwrap()]);
    assert_ok(&a, "pgo");
    let stderr = text(&a.stderr);
    assert_eq!(stderr.matches("warning:").count(), 1, "{stderr}");
    assert!(
        stderr.contains("indefinite_coupling.g2o:20: 2 edge"),
        "{stderr}"
    );
    let b = flowloop(dir.path(), &["pgo", "blocks.g2o"]);
    assert_ok(&b, "pgo blocks");
    assert!(text(&b.stderr).is_empty(), "{}", text(&b.stderr));
    assert!((objective(&a) - objective(&b)).abs() <= 1e-6 * objective(&b));

    // What no tool can use stays an error: a rotation block that is not positive definite.
    let bad = dir.path().join("bad.g2o");
    let mut lines: Vec<String> = src.lines().map(str::to_string).collect();
    let l = &mut lines[19];
    let mut toks: Vec<&str> = l.split_whitespace().collect();
    // The last upper-triangular entry is the rotation block's (rz, rz) information.
    let n = toks.len();
    toks[n - 1] = "-100.0";
    *l = toks.join(" ");
    std::fs::write(&bad, lines.join("\n") + "\n").unwrap();
    let e = read_g2o(&bad).unwrap_err().to_string();
    assert!(
        e.contains("bad.g2o:20: information matrix is not positive definite")
            && e.contains("its translation or rotation block is not positive definite either"),
        "{e}"
    );
}

fn wait_for_lines(path: &Path, n: usize, child: &mut std::process::Child) -> usize {
    let start = Instant::now();
    loop {
        let lines = std::fs::read_to_string(path).map_or(0, |t| t.lines().count());
        if lines >= n {
            return lines;
        }
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run ended before {n} lines"
        );
        assert!(
            start.elapsed() < Duration::from_secs(300),
            "no {n} lines after 300 s"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Complete KITTI lines only: every line has 12 numbers and the file ends with a newline.
fn assert_complete_lines(path: &Path) -> usize {
    let t = std::fs::read_to_string(path).unwrap();
    assert!(
        t.is_empty() || t.ends_with('\n'),
        "partial last line: {:?}",
        t.lines().last()
    );
    for (i, l) in t.lines().enumerate() {
        let n = l
            .split_whitespace()
            .filter(|v| v.parse::<f64>().is_ok())
            .count();
        assert_eq!(n, 12, "line {}: {l}", i + 1);
    }
    read_kitti_poses(path).map_or(0, |p| p.len())
}

fn long_run(dir: &Path, extra: &[&str]) -> std::process::Child {
    Command::new(env!("CARGO_BIN_EXE_flowloop"))
        .current_dir(dir)
        .args([
            "run",
            "synth",
            "--frames",
            "2000",
            "--width",
            "96",
            "--height",
            "72",
            "--out",
            "out/t.txt",
        ])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn flowloop")
}

/// `kill -9` in the middle of a run: the trajectory file holds every frame written so far as
/// complete lines (it is written a line per frame as the run goes).
#[test]
fn a_killed_run_leaves_only_complete_trajectory_lines() {
    let dir = common::tempdir();
    let mut child = long_run(dir.path(), &[]);
    let seen = wait_for_lines(&dir.path().join("out/t.txt"), 8, &mut child);
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let n = assert_complete_lines(&dir.path().join("out/t.txt"));
    assert!(n >= seen && n < 2000, "{n} poses after seeing {seen}");
}

/// SIGTERM: the run stops after the current frame, finishes every output and exits with
/// 128 + 15.
#[cfg(unix)]
#[test]
fn sigterm_stops_the_run_and_finishes_the_files() {
    let dir = common::tempdir();
    let extra: &[&str] = if cfg!(feature = "mcap") {
        &["--mcap-out", "out/r.mcap", "--g2o", "out/g.g2o"]
    } else {
        &["--g2o", "out/g.g2o"]
    };
    let mut child = long_run(dir.path(), extra);
    wait_for_lines(&dir.path().join("out/t.txt"), 8, &mut child);
    let kill = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());
    let out = child.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(143), "{}", text(&out.stderr));
    let stderr = text(&out.stderr);
    assert!(stderr.contains("interrupted by signal 15"), "{stderr}");
    let n = assert_complete_lines(&dir.path().join("out/t.txt"));
    let stdout = text(&out.stdout);
    assert!(stdout.contains(&format!("{n} frames in")), "{n}: {stdout}");
    assert!((8..2000).contains(&n), "{n} lines");
    assert!(read_g2o(&dir.path().join("out/g.g2o")).unwrap().num_nodes() >= 1);
    #[cfg(feature = "mcap")]
    {
        // A finished bag (with its summary), one pose per processed frame.
        let t = flowloop::input::read_pose_topic(&dir.path().join("out/r.mcap"), "/flowloop/pose")
            .unwrap();
        assert_eq!(t.len(), n);
        let info = flowloop(dir.path(), &["mcap-info", "out/r.mcap"]);
        assert_ok(&info, "mcap-info");
    }
}

/// `flowloop run kitti` measures the scale from the road with KITTI's camera height unless
/// told otherwise: over KITTI 00's first 30 frames (about 26 m) its path length is the true
/// one within 15 % (measured: 0.95-1.0 of it), while `--camera-height 0` (the map's scale,
/// whose unit is the first step) is not metric (measured: 1.41); a negative height is refused,
/// naming the flag.
#[test]
fn run_kitti_is_metric_with_the_road_scale_by_default() {
    let dir = tempfile::tempdir().unwrap();
    let seq = common::shared_data("kitti/00-first100");
    let seq = seq.to_str().unwrap();
    let length = |poses: &[Se3]| -> f64 {
        poses
            .windows(2)
            .map(|w| (w[1].translation - w[0].translation).norm())
            .sum()
    };
    let truth = length(&read_kitti_poses(&Path::new(seq).join("poses.txt")).unwrap()[..30]);
    let mut lengths = Vec::new();
    for height in [None, Some("0")] {
        let mut args = vec![
            "run",
            "kitti",
            seq,
            "--max-frames",
            "30",
            "--loop-closure",
            "none",
            "--out",
            "out.txt",
        ];
        if let Some(h) = height {
            args.extend(["--camera-height", h]);
        }
        let out = flowloop(dir.path(), &args);
        assert!(out.status.success(), "{}", text(&out.stderr));
        let poses = read_kitti_poses(&dir.path().join("out.txt")).unwrap();
        assert_eq!(poses.len(), 30);
        lengths.push(length(&poses) / truth);
    }
    eprintln!(
        "path length / true length: road {:.3}, map {:.3}",
        lengths[0], lengths[1]
    );
    assert!(
        (lengths[0] - 1.0).abs() < 0.15,
        "road scale: {}",
        lengths[0]
    );
    assert!((lengths[1] - 1.0).abs() > 0.15, "map scale: {}", lengths[1]);
    let out = flowloop(
        dir.path(),
        &[
            "run",
            "kitti",
            seq,
            "--camera-height",
            "-1",
            "--out",
            "x.txt",
        ],
    );
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains("--camera-height"),
        "{}",
        text(&out.stderr)
    );
}

/// A command whose standard output is a closed pipe (`flowloop eval ... | head -0`) ends
/// without a panic (before: "failed printing to stdout: Broken pipe" and a backtrace).
#[cfg(unix)]
#[test]
fn a_closed_output_pipe_is_not_a_panic() {
    let poses = common::shared_data("kitti/00-first100/poses.txt");
    let poses = poses.to_str().unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_flowloop"))
        .args(["eval", "--gt", poses, "--est", poses, "--json"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Close the reading end before the command prints.
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let err = text(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
}
