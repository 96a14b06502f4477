#!/usr/bin/env bash
# Runs every cargo-fuzz target (or the ones named) for SECONDS each and prints, per target, the
# executions, the crashes (files written to artifacts/TARGET/ by this run) and the coverage
# (libFuzzer's `cov:` edges and `ft:` features at the end of the run).
#
#   fuzz/run.sh [SECONDS] [TARGET...]          (default 60 s, every target)
#
# Needs the nightly toolchain and `cargo install cargo-fuzz`. Seed corpora are made from small
# cut-down copies of ../shared/data fixtures (or $FLOWLOOP_SHARED_DATA) and tiny generated files,
# under fuzz/corpus/TARGET (not committed); what libFuzzer finds is added there. Environment:
#   FUZZ_FEATURES   cargo features of the fuzz crate (default "mcap,learned"; the `mcap` and
#                   `safetensors` targets need them, the others are built without)
#   FUZZ_SANITIZER  -s argument of cargo fuzz (default "none": flowloop has no unsafe code, so
#                   the run checks panics, overflows (debug assertions are on) and hangs; use
#                   "address" for ASan)
#   FUZZ_RSS_MB     libFuzzer's memory limit (default 2048)
#   FUZZ_RUNS       stop a target after this many executions too (default: no limit), e.g.
#                   `FUZZ_RUNS=1000000 fuzz/run.sh 600` runs each for 10^6 executions or 10 min
# A crash stops that target's run (libFuzzer's default) and is reported; reproduce it with
# `cargo +nightly fuzz run -s none --features mcap,learned TARGET artifacts/TARGET/crash-...`, minimise it with `cargo +nightly
# fuzz tmin TARGET FILE`, and keep it as a unit test of the reader.
set -euo pipefail
cd "$(dirname "$0")"

secs="${1:-60}"
shift || true
features="${FUZZ_FEATURES:-mcap,learned}"
sanitizer="${FUZZ_SANITIZER:-none}"
rss="${FUZZ_RSS_MB:-2048}"
runs="${FUZZ_RUNS:--1}"
data="${FLOWLOOP_SHARED_DATA:-../../shared/data}"
fuzz=(cargo +nightly fuzz)

if [ "$#" -gt 0 ]; then
  targets=("$@")
else
  mapfile -t targets < <("${fuzz[@]}" list)
  case ",$features," in *,mcap,*) ;; *) targets=("${targets[@]/mcap/}") ;; esac
  case ",$features," in *,learned,*) ;; *) targets=("${targets[@]/safetensors/}") ;; esac
fi

seed() { # seed TARGET NAME < bytes
  mkdir -p "corpus/$1"
  cat >"corpus/$1/seed-$2"
}
prefixed() { # prefixed BYTE FILE: the file with one selector byte in front
  printf "\\x$(printf %02x "$1")"
  cat "$2"
}
have() { [ -e "$data/$1" ]; }

# --- seed corpora ------------------------------------------------------------------------------
if have kitti/00-first100/calib.txt; then
  prefixed 0 "$data/kitti/00-first100/calib.txt" | seed kitti calib
  prefixed 2 <(head -n 5 "$data/kitti/00-first100/poses.txt") | seed kitti poses
fi
printf '\x01%s\n' 0.000000e+00 1.036788e-01 | seed kitti times
have trajectories/evo-testdata/freiburg1_xyz-groundtruth.txt &&
  head -n 12 "$data/trajectories/evo-testdata/freiburg1_xyz-groundtruth.txt" | seed tum fr1
have trajectories/evo-testdata/fr2_desk_ORB.txt &&
  head -n 6 "$data/trajectories/evo-testdata/fr2_desk_ORB.txt" | seed tum orb
printf '%s\n' '#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z []' \
  '1403715273262142976,0.878612,2.142470,0.947262,0.060514,-0.828459,-0.058956,-0.553641' \
  '1403715273267142912,0.878554,2.142411,0.947203,0.060432,-0.828479,-0.058830,-0.553646,0.1,0.2' |
  seed euroc v1
have tartanair/sample-first60/pose_left.txt &&
  head -n 8 "$data/tartanair/sample-first60/pose_left.txt" | seed tartanair_poses sample
have posegraph/g2o/tinyGrid3D.g2o && seed g2o tiny3d <"$data/posegraph/g2o/tinyGrid3D.g2o"
have posegraph/g2o/intel.g2o && head -n 40 "$data/posegraph/g2o/intel.g2o" | seed g2o intel
seed g2o coupling <../tests/fixtures/indefinite_coupling.g2o
printf 'VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0.1\nEDGE_SE2 0 1 1 0 0.1 10 0 0 10 0 100\nFIX 0\n' | seed g2o se2
python3 - <<'PY'
import struct, zlib, os
def put(t, n, b):
    os.makedirs(f"corpus/{t}", exist_ok=True)
    open(f"corpus/{t}/seed-{n}", "wb").write(b)
put("flo", "3x2", b"PIEH" + struct.pack("<ii", 3, 2) + struct.pack("<12f", *[0.5 * i for i in range(12)]))
h = "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }"
h += " " * ((64 - (10 + len(h) + 1) % 64) % 64) + "\n"
put("npy", "2x3", b"\x93NUMPY\x01\x00" + struct.pack("<H", len(h)) + h.encode() + struct.pack("<6f", *range(6)))
put("folder_calibration", "pinhole", b"718.856 718.856 607.1928 185.2157\n")
put("folder_calibration", "radtan", b"# fx fy cx cy k1 k2 p1 p2 k3\n458.654 457.296 367.215 248.375 -0.28340811 0.07395907 0.00019359 1.76187114e-05 0\n")
def png(w, h, gray):
    raw = b"".join(b"\x00" + bytes(gray[y * w:(y + 1) * w]) for y in range(h))
    chunk = lambda t, d: struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d))
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")
put("frame_image", "png", b"\x00" + png(8, 4, [(x * 9) % 256 for x in range(32)]))
put("frame_image", "pgm", b"\x02" + b"P5 4 2 255\n" + bytes(range(0, 160, 20)))
cdr = lambda body: b"\x00\x01\x00\x00" + body
hdr = struct.pack("<iI", 1, 2) + struct.pack("<I", 4) + b"cam\x00"
img = hdr + struct.pack("<II", 2, 2) + struct.pack("<I", 6) + b"mono8\x00" + b"\x00\x00" + b"\x00" + b"\x00\x00\x00" + struct.pack("<I", 2) + struct.pack("<I", 4) + bytes(4)
put("ros2_cdr", "image", b"\x00" + cdr(img))
put("ros2_cdr", "compressed", b"\x01" + cdr(hdr + struct.pack("<I", 4) + b"png\x00" + struct.pack("<I", 3) + b"abc"))
pose = hdr + struct.pack("<7d", 1, 2, 3, 0, 0, 0, 1)
put("ros2_cdr", "pose", b"\x03" + cdr(pose))
put("ros2_cdr", "path", b"\x04" + cdr(hdr + struct.pack("<I", 1) + pose))
put("foxglove", "raw-json", b"\x01" + b'{"timestamp":{"sec":1,"nsec":2},"frame_id":"cam","width":2,"height":1,"encoding":"mono8","step":2,"data":"AAA="}')
put("foxglove", "compressed-json", b"\x03" + b'{"timestamp":{"sec":1,"nsec":2},"frame_id":"cam","format":"png","data":"iVBORw0KGgo="}')
put("foxglove", "calib-json", b"\x05" + b'{"timestamp":{"sec":1,"nsec":0},"frame_id":"cam","width":640,"height":480,"distortion_model":"plumb_bob","D":[0,0,0,0,0],"K":[500,0,320,0,500,240,0,0,1],"R":[1,0,0,0,1,0,0,0,1],"P":[500,0,320,0,0,500,240,0,0,0,1,0]}')
put("foxglove", "raw-pb", b"\x00" + bytes([0x0a, 0x04, 0x08, 0x01, 0x10, 0x02, 0x1a, 0x03]) + b"cam" + bytes([0x20, 0x02, 0x28, 0x01, 0x32, 0x05]) + b"mono8" + bytes([0x38, 0x02, 0x42, 0x02, 0x00, 0x01]))
put("slam_config", "keys", b'odometry = "geometric"\nloop_closure = "raw"\nground_truth_scale = false\n[keyframes]\nmin_parallax_px = 20.0\nmax_rotation_deg = 5.0\nmax_interval_s = 1.0\n[geometric]\nmax_features = 300\nfast_thresholds = [20.0, 10.0]\n[loop_closer]\ncandidates = 5\nspatial_radius = 10.0\n[loop_closer.verify]\norb_keypoints = 500\n')
put("slam_config", "learned", b'odometry = "learned"\n[learned]\ninput_size = [640, 192]\npose_source = "flow_essential"\n')
PY
for bag in mcap/turtlebot-nav2-odom-tf/nav2_turtlebot.mcap mcap/kitti00-ros2-raw/kitti00_f0-29_ros2_raw.mcap; do
  have "$bag" && head -c 65536 "$data/$bag" | seed mcap "$(basename "$bag" .mcap)"
done
[ -f ../weights/vpr/student.safetensors ] && seed safetensors student <../weights/vpr/student.safetensors

# --- build once, run each target ---------------------------------------------------------------
"${fuzz[@]}" build -s "$sanitizer" --features "$features" >&2
bin="target/$(rustc +nightly -vV | sed -n 's/^host: //p')/release"
printf '%-20s %12s %8s %8s %8s %8s %6s\n' target executions exec/s seconds cov ft crashes
for t in "${targets[@]}"; do
  [ -n "$t" ] || continue
  mkdir -p "corpus/$t" "artifacts/$t"
  before=$(find "artifacts/$t" -type f | wc -l)
  t0=$SECONDS
  log="artifacts/$t.log"
  # The binary built above, run directly: `cargo fuzz run` would rebuild after any source
  # change and, after a crash, build a debug copy to print the input.
  "$bin/$t" -artifact_prefix="artifacts/$t/" -max_total_time="$secs" -runs="$runs" -rss_limit_mb="$rss" \
    -timeout=10 -print_final_stats=1 "corpus/$t" >"$log" 2>&1 || true
  after=$(find "artifacts/$t" -type f | wc -l)
  execs=$(sed -n 's/^stat::number_of_executed_units: *//p' "$log" | tail -n 1)
  rate=$(sed -n 's/^stat::average_exec_per_sec: *//p' "$log" | tail -n 1)
  cov=$(grep -o 'cov: [0-9]*' "$log" | tail -n 1 | cut -d' ' -f2)
  ft=$(grep -o 'ft: [0-9]*' "$log" | tail -n 1 | cut -d' ' -f2)
  printf '%-20s %12s %8s %8s %8s %8s %6s\n' "$t" "${execs:-?}" "${rate:-?}" "$((SECONDS - t0))" "${cov:-?}" "${ft:-?}" "$((after - before))"
  if [ "$after" -gt "$before" ]; then
    grep -m 3 -E "panicked|ERROR: libFuzzer|SUMMARY" "$log" | sed 's/^/    /' || true
  fi
done
