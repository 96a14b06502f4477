#!/usr/bin/env bash
# flowloop's geometric odometry against the OpenCV LK + 5-point baseline (benches/opencv_vo.py),
# in the same command, on the real KITTI fixtures: frames/s of both and their ratio, and the
# Sim(3) ATE and KITTI drift of both trajectories (flowloop eval).
#
#   benches/vo_vs_opencv.sh [FLOWLOOP_BINARY]
#
# Needs `pip install opencv-python-headless evo` (evo only for cross-checks) and the fixtures in
# ../shared/data (FLOWLOOP_SHARED_DATA elsewhere).
set -euo pipefail
cd "$(dirname "$0")/.."
data="${FLOWLOOP_SHARED_DATA:-../shared/data}"
bin="${1:-}"
if [ -z "$bin" ]; then
  cargo build --release --bin flowloop
  bin="${CARGO_TARGET_DIR:-target}/release/flowloop"
fi
py="${FLOWLOOP_PYTHON:-python3}"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
printf '%-18s %12s %12s %7s %10s %10s %9s %9s\n' sequence "flowloop f/s" "OpenCV f/s" ratio \
  "ATE fl (m)" "ATE cv (m)" "t_rel fl" "t_rel cv"
for seq in kitti/00-first100 kitti/07-video-0-499; do
  dir="$data/$seq"
  fl_json="$("$bin" run kitti "$dir" --loop-closure none --out "$tmp/fl.txt" --json)"
  cv_json="$("$py" benches/opencv_vo.py "$dir" "$tmp/cv.txt")"
  fps() { "$py" -c 'import json,sys; print(f"{json.loads(sys.stdin.read())["frames_per_second"]:.1f}")'; }
  fl_fps="$(fps <<< "$fl_json")"
  cv_fps="$(fps <<< "$cv_json")"
  ate() {
    "$bin" eval --gt "$dir/poses.txt" --est "$1" --align sim3 --json 2>/dev/null |
      "$py" -c 'import json,sys; d=json.load(sys.stdin); print(f"{d["rmse"]:.3f}")' 2>/dev/null || echo "-"
  }
  trel() {
    "$bin" eval --gt "$dir/poses.txt" --est "$1" --metric kitti --align sim3 --json 2>/dev/null |
      "$py" -c 'import json,sys; d=json.load(sys.stdin); print(f"{d["t_rel_percent"]:.2f}%")' 2>/dev/null || echo "-"
  }
  printf '%-18s %12s %12s %7s %10s %10s %9s %9s\n' "$(basename "$seq")" "$fl_fps" "$cv_fps" \
    "$("$py" -c "print(f'{$fl_fps / $cv_fps:.2f}x')")" "$(ate "$tmp/fl.txt")" "$(ate "$tmp/cv.txt")" \
    "$(trel "$tmp/fl.txt")" "$(trel "$tmp/cv.txt")"
done
