#!/usr/bin/env bash
# Sim(3) ATE of the geometric odometry on a KITTI sequence over RANSAC seeds, over all frames
# and from a start frame on (KITTI 00's ground truth is wrong over frames 0-14:
# benches/kitti_stereo_steps.py), with the medians.
#
#   benches/kitti_seeds.sh [FLOWLOOP] [SEQUENCE] [FROM]
#
# FLOWLOOP defaults to target/release/flowloop, SEQUENCE to ../shared/data/kitti/00-first100,
# FROM to 14. SEEDS (default "0 1 ... 19") picks the seeds; EXTRA adds lines to the
# [geometric] table of the configuration (e.g. EXTRA='camera_height = 0').
set -euo pipefail
bin="${1:-target/release/flowloop}"
seq="${2:-../shared/data/kitti/00-first100}"
from="${3:-14}"
seeds="${SEEDS:-$(seq -s ' ' 0 19)}"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
tail -n +"$((from + 1))" "$seq/poses.txt" > "$tmp/gt_from.txt"
rmse() { "$bin" eval --gt "$1" --est "$2" --align sim3 --json |
  python3 -c 'import json, sys; print("%.3f" % json.load(sys.stdin)["rmse"])'; }
all=() part=()
for seed in $seeds; do
  printf '[geometric]\nseed = %d\n%b\n' "$seed" "${EXTRA:-}" > "$tmp/cfg.toml"
  "$bin" run kitti "$seq" --loop-closure none --config "$tmp/cfg.toml" --out "$tmp/est.txt" > /dev/null
  tail -n +"$((from + 1))" "$tmp/est.txt" > "$tmp/est_from.txt"
  a="$(rmse "$seq/poses.txt" "$tmp/est.txt")"
  b="$(rmse "$tmp/gt_from.txt" "$tmp/est_from.txt")"
  echo "seed $seed: ATE $a m over all frames, $b m from frame $from on"
  all+=("$a") part+=("$b")
done
median() { printf '%s\n' "$@" | sort -g | python3 -c 'import sys, statistics; print("%.3f" % statistics.median(float(x) for x in sys.stdin))'; }
echo "median: $(median "${all[@]}") m over all frames, $(median "${part[@]}") m from frame $from on"
