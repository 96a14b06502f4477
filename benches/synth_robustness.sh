#!/usr/bin/env bash
# Robustness sweep of the default (geometric) odometry on the synthetic loop route (issue #17):
# every combination of image size, frames per lap and route seed, odometry only
# (`--loop-closure none`). For each run it prints the keyframes, the frames on which the
# odometry held the pose (no motion measured) and those on which it lost the tracking (motion
# predicted, restarted there), the Sim(3) ATE, the route length and
# the ATE as a fraction of the route, and flags a run whose trajectory is constant or lost (the
# Sim(3) alignment is impossible, or the run failed). A summary line per size and frame count
# gives the median and worst ATE fraction.
#
#   benches/synth_robustness.sh [FLOWLOOP_BINARY]
#
# SIZES (default "320x240 640x480"), FRAMES (frames per lap, default "100 200 300") and SEEDS
# (route seeds, default "0 1 2 3 4 5 6 7") choose the cases; without a binary it builds the
# release one. One run takes 5-60 s on the 2-core machine (mostly rendering); the default 48
# cases take about 25 minutes.
set -euo pipefail
cd "$(dirname "$0")/.."

if [ $# -ge 1 ]; then
  bin="$1"
else
  cargo build --release --bin flowloop
  bin="${CARGO_TARGET_DIR:-target}/release/flowloop"
fi
sizes="${SIZES:-320x240 640x480}"
frames_list="${FRAMES:-100 200 300}"
seeds="${SEEDS:-0 1 2 3 4 5 6 7}"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

row='%-8s %6s %4s %9s %5s %5s %10s %9s %8s  %s\n'
printf "$row" size frames seed keyframes held lost "ATE (m)" "route (m)" "ATE/len" status
for size in $sizes; do
  w="${size%x*}"
  h="${size#*x}"
  for frames in $frames_list; do
    : > "$tmp/fractions"
    for seed in $seeds; do
      json="$tmp/run.json"
      if "$bin" run synth --frames "$frames" --width "$w" --height "$h" --seed "$seed" \
        --loop-closure none --eval --json --out "$tmp/traj.txt" > "$json" 2> "$tmp/err"; then
        python3 - "$json" "$size" "$frames" "$seed" "$row" "$tmp/fractions" <<'EOF'
import json, sys
path, size, frames, seed, row, fractions = sys.argv[1:]
d = json.load(open(path))
length = d.get("ground_truth_length_m", float("nan"))
if "ape_sim3_odometry" in d:
    ate = d["ape_sim3_odometry"]["rmse"]
    status = "ok"
else:
    ate = d["ape_unaligned_odometry"]["rmse"]
    status = "CONSTANT or degenerate: " + d.get("sim3_alignment_failed", "")
frac = ate / length if length > 0 else float("nan")
if status == "ok":
    open(fractions, "a").write(f"{frac}\n")
else:
    open(fractions, "a").write("inf\n")
print(row.replace("\\n", "") % (size, frames, seed, d["keyframes"], d["odometry_held_frames"],
      d["odometry_lost_frames"], f"{ate:.2f}", f"{length:.1f}", f"{100 * frac:.1f} %", status))
EOF
      else
        printf "$row" "$size" "$frames" "$seed" - - - - - - "FAILED: $(tail -n 1 "$tmp/err")"
        echo inf >> "$tmp/fractions"
      fi
    done
    python3 - "$tmp/fractions" "$size" "$frames" <<'EOF'
import math, statistics, sys
path, size, frames = sys.argv[1:]
v = [float(x) for x in open(path).read().split()]
bad = sum(1 for x in v if math.isinf(x))
ok = sorted(x for x in v if not math.isinf(x))
med = 100 * statistics.median(v) if v and not math.isinf(statistics.median(v)) else float("inf")
worst = 100 * max(ok) if ok else float("nan")
print(f"summary {size} {frames} frames/lap: {len(v)} runs, {bad} constant, lost or failed; "
      f"ATE / route length median {med:.1f} %, worst of the others {worst:.1f} %")
EOF
  done
done
