#!/usr/bin/env bash
# flowloop's geometric odometry against the OpenCV LK + 5-point baseline (benches/opencv_vo.py),
# in the same command, on the real KITTI fixtures: frames/s of both and their ratio, the
# Sim(3) ATE and KITTI drift of both trajectories (flowloop eval), and flowloop's milliseconds
# per frame by stage.
#
#   benches/vo_vs_opencv.sh [FLOWLOOP_BINARY]
#
# SEEDS (default "0") lists the RANSAC seeds (`[geometric] seed`) flowloop runs with, one row
# each: the monocular scale chain is sensitive to the 5-point inlier sets, so one seed is one
# draw (on 07-video-0-499, seeds 0-3 gave t_rel from 7 % to 18 %); report the spread, e.g.
# `SEEDS="0 1 2 3" benches/vo_vs_opencv.sh`. The OpenCV baseline runs once per sequence.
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
seeds="${SEEDS:-0}"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

# field KEY FORMAT: KEY of the JSON object on stdin, printed with the %-FORMAT, or "-".
field() {
  "$py" -c 'import json,sys; print(sys.argv[2] % json.load(sys.stdin)[sys.argv[1]])' "$1" "$2" \
    2> /dev/null || echo "-"
}
# (A failed evaluation, e.g. no 100 m segment for the KITTI metric, prints "-".)
ate() { { "$bin" eval --gt "$1" --est "$2" --align sim3 --json 2> /dev/null || true; } | field rmse "%.3f"; }
trel() {
  { "$bin" eval --gt "$1" --est "$2" --metric kitti --align sim3 --json 2> /dev/null || true; } |
    field t_rel_percent "%.2f%%"
}

row='%-16s %5s %12s %12s %7s %10s %10s %9s %9s\n'
# shellcheck disable=SC2059
printf "$row" sequence seed "flowloop f/s" "OpenCV f/s" ratio "ATE fl (m)" "ATE cv (m)" \
  "t_rel fl" "t_rel cv"
stages=()
for seq in kitti/00-first100 kitti/07-video-0-499; do
  dir="$data/$seq"
  gt="$dir/poses.txt"
  cv_fps="$("$py" benches/opencv_vo.py "$dir" "$tmp/cv.txt" | field frames_per_second "%.1f")"
  cv_ate="$(ate "$gt" "$tmp/cv.txt")"
  cv_trel="$(trel "$gt" "$tmp/cv.txt")"
  for seed in $seeds; do
    printf '[geometric]\nseed = %d\n' "$seed" > "$tmp/seed.toml"
    "$bin" run kitti "$dir" --loop-closure none --config "$tmp/seed.toml" \
      --out "$tmp/fl.txt" --json > "$tmp/fl.json"
    fl_fps="$(field frames_per_second "%.1f" < "$tmp/fl.json")"
    stages+=("$(basename "$seq") seed $seed: $("$py" -c 'import json,sys
d = json.load(sys.stdin).get("odometry_ms_per_frame", {})
print(", ".join("%s %.1f" % kv for kv in d.items()))' < "$tmp/fl.json")")
    ratio="$("$py" -c "print('%.2fx' % ($fl_fps / $cv_fps))" 2> /dev/null || echo "-")"
    # shellcheck disable=SC2059
    printf "$row" "$(basename "$seq")" "$seed" "$fl_fps" "$cv_fps" "$ratio" \
      "$(ate "$gt" "$tmp/fl.txt")" "$cv_ate" "$(trel "$gt" "$tmp/fl.txt")" "$cv_trel"
  done
done
echo
echo "flowloop odometry, milliseconds per frame by stage:"
printf '  %s\n' "${stages[@]}"
