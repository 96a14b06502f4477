#!/usr/bin/env bash
# Trains the `tiny` flow backbone + triple head in phases, each resumable, on the CPU or on a
# CUDA GPU (the same recipe; a GPU only runs it faster).
#
#   scripts/train-tiny.sh PHASE STEPS [more `flowloop train` flags]
#
# PHASE
#   a  flow only: FlyingChairs-style layered pairs (displacements x0.6; rendered and
#      photographic textures), flow loss alone
#   a2 large displacements: phase A's pairs with the full displacement ranges (up to 20 % of
#      the width), every second step at 320x240, so that motions of 4-8 cells of the 1/8 grid
#      (FlyingChairs at 512x384 reaches 10) are trained; starts from phase A's weights
#   b  flow on VO pairs too: valid pixels only (occluded / out of view dropped), ground truth
#      beyond 64 px dropped, per-pair normalised loss; half layered pairs so A is not forgotten;
#      starts from phase A2's weights
#   d  finer flow at FlyingChairs-like sizes: phase B's mixture (VO + layered pairs), every
#      second step at 320x240, a lower learning rate; starts from phase B's weights. Stopped
#      at step 1500: it loses the large displacements (weights/train/README.md)
#   e  phase D with the large displacements kept: layered pairs at phase A2's full ranges,
#      VO ground truth up to 128 px, every second step at 320x240; starts from phase B's
#      weights (judge it on the `fast` route too, weights/train/README.md)
#   c  pose and place heads alone: the pose + place losses with detached head inputs and the
#      flow loss off, so the backbone keeps phase B's flow; starts from phase B
#
# Every phase writes weights/train/phase-P.safetensors (inference weights), .ckpt (parameters,
# AdamW moments and step: commit it, and `--resume` continues exactly on any machine) and
# .log.jsonl (losses, held-out evaluations). An existing checkpoint of the phase is resumed;
# otherwise the phase starts from the previous phase's weights (`--init`).
#
# Environment: DEVICE=cpu|cuda (default: cuda when nvidia-smi sees a GPU), THREADS (CPU
# threads, default 1), FLOWLOOP (a prebuilt binary; default: build it with cargo),
# FLOWLOOP_DATA (the shared data folder with the photographs and FlyingChairs; default
# ../shared/data).
set -euo pipefail
cd "$(dirname "$0")/.."

phase="${1:?usage: scripts/train-tiny.sh a|a2|b|d|e|c STEPS [flags]}"
steps="${2:?usage: scripts/train-tiny.sh a|a2|b|d|e|c STEPS [flags]}"
shift 2

if [ -z "${DEVICE:-}" ]; then
  if command -v nvidia-smi > /dev/null && nvidia-smi -L > /dev/null 2>&1; then
    DEVICE=cuda
  else
    DEVICE=cpu
  fi
fi
threads="${THREADS:-1}"

if [ -z "${FLOWLOOP:-}" ]; then
  features="cli,learned"
  [ "$DEVICE" = cuda ] && features="$features,cuda"
  cargo build --release --no-default-features --features "$features" --bin flowloop
  FLOWLOOP="${CARGO_TARGET_DIR:-target}/release/flowloop"
fi

dir=weights/train
mkdir -p "$dir"
out="$dir/phase-$phase.safetensors"

common=(--preset tiny --steps "$steps" --out "$out" --device "$DEVICE" --threads "$threads"
  --seed 0 --log-every 20 --eval-every 500 --checkpoint-every 100 --eval-route-seeds 0,1,2,3)
# Photographs that texture the layered pairs beside the rendered views (phase A from step
# 7000 on): TartanAir's colour frames and KITTI 00's grey ones, at full and half size. Their
# appearance is seen, never their motion; KITTI 07, the real drift benchmark, stays unseen.
data="${FLOWLOOP_DATA:-../shared/data}"
photos=(--layered-photos "$data/tartanair/sample-first60/image_left"
  --layered-photos "$data/kitti/00-first100/image_0" --eval-flo "$data/flow/flyingchairs")
case "$phase" in
  a)
    prev=""
    recipe=(--lr 6e-4 --warmup 300 --batch 0 --layered 4 --layered-scale 0.6 --layered-bank 512 --places 0
      --loss-weights 1,0,0 --isolate-heads "${photos[@]}")
    ;;
  a2)
    prev="$dir/phase-a.safetensors"
    recipe=(--lr 3e-4 --warmup 100 --batch 0 --layered 4 --layered-scale 1.0 --layered-bank 512
      --sizes 160x120,320x240 --places 0 --loss-weights 1,0,0 --isolate-heads "${photos[@]}")
    ;;
  b)
    prev="$dir/phase-a2.safetensors"
    recipe=(--lr 3e-4 --warmup 100 --batch 2 --layered 2 --layered-scale 0.6 --layered-bank 512 --max-flow 64
      --normalised-flow-loss --places 0 --loss-weights 1,0,0 --isolate-heads --grayscale 0.3
      "${photos[@]}")
    ;;
  d)
    prev="$dir/phase-b.safetensors"
    recipe=(--lr 2e-4 --warmup 100 --batch 2 --layered 2 --layered-scale 0.6 --layered-bank 512 --max-flow 64
      --sizes 160x120,320x240 --normalised-flow-loss --places 0 --loss-weights 1,0,0 --isolate-heads
      --grayscale 0.3 "${photos[@]}")
    ;;
  e)
    prev="$dir/phase-b.safetensors"
    recipe=(--lr 2e-4 --warmup 100 --batch 2 --layered 2 --layered-scale 1.0 --layered-bank 512 --max-flow 128
      --sizes 160x120,320x240 --normalised-flow-loss --places 0 --loss-weights 1,0,0 --isolate-heads
      --grayscale 0.3 "${photos[@]}")
    ;;
  c)
    # The heads alone: the flow loss is off and the heads' inputs are detached, so the backbone
    # (phase B's flow) does not change. A first phase C with the flow loss on (weight 1,
    # 4 VO + 1 layered pairs per step) made the flow worse within 1000 steps
    # (weights/train/README.md).
    prev="$dir/phase-b.safetensors"
    recipe=(--lr 3e-4 --warmup 100 --batch 4 --layered 0 --layered-scale 0.6 --layered-bank 0 --places 4 --views 3
      --loss-weights 0,1,1 --isolate-heads --grayscale 0.3 --eval-flo "$data/flow/flyingchairs")
    ;;
  *)
    echo "unknown phase '$phase' (a, a2, b, d, e or c)" >&2
    exit 2
    ;;
esac

if [ -f "$out.ckpt" ]; then
  start=(--resume)
elif [ -n "$prev" ]; then
  [ -f "$prev" ] || { echo "phase $phase starts from $prev, which does not exist" >&2; exit 1; }
  start=(--init "$prev")
else
  start=()
fi

echo "phase $phase on $DEVICE: $FLOWLOOP train ${common[*]} ${recipe[*]} ${start[*]} $*"
RAYON_NUM_THREADS="$threads" CANDLE_NUM_THREADS="$threads" \
  "$FLOWLOOP" train "${common[@]}" "${recipe[@]}" "${start[@]}" "$@"

# Provenance: the commit, the command (in the log's start events) and the last evaluation.
{
  echo "phase $phase, $(date -u +%FT%TZ), commit $(git rev-parse --short HEAD 2>/dev/null || echo unknown), device $DEVICE"
  grep '"event":"eval"' "$out.log.jsonl" | tail -n 1
} >> "$dir/phase-$phase.provenance.txt"
