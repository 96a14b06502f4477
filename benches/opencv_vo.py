#!/usr/bin/env python3
"""The usual OpenCV monocular VO baseline (issue: classical odometry that beats OpenCV).

goodFeaturesToTrack (2000 corners, quality 0.001, re-detected when fewer than 1000 tracks
remain), calcOpticalFlowPyrLK with OpenCV's defaults (21x21 window, 3 levels),
findEssentialMat (RANSAC, 1 px, p 0.999) + recoverPose, unit steps. Reads a KITTI odometry
folder (image_0/*.png, calib.txt P0), writes KITTI-format poses (world_from_cam) and prints one
JSON line with the frame count and the wall time (image reading included, as in
`flowloop run kitti`).

    python3 benches/opencv_vo.py SEQ_DIR OUT_POSES
"""
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np


def intrinsics(seq: Path) -> np.ndarray:
    for line in (seq / "calib.txt").read_text().splitlines():
        if line.startswith("P0:"):
            p = np.array([float(v) for v in line.split()[1:13]]).reshape(3, 4)
            return p[:, :3]
    raise SystemExit(f"{seq / 'calib.txt'}: no P0 line")


def main() -> None:
    seq, out = Path(sys.argv[1]), Path(sys.argv[2])
    k = intrinsics(seq)
    files = sorted((seq / "image_0").glob("*.png"))
    t0 = time.perf_counter()
    world_from_cam = np.eye(4)
    poses = [world_from_cam.copy()]
    prev = cv2.imread(str(files[0]), cv2.IMREAD_GRAYSCALE)
    pts = cv2.goodFeaturesToTrack(prev, 2000, 0.001, 7)
    for f in files[1:]:
        cur = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        nxt, status, _ = cv2.calcOpticalFlowPyrLK(prev, cur, pts, None)
        good = status.reshape(-1) == 1
        p0, p1 = pts[good], nxt[good]
        if len(p0) >= 8:
            e, mask = cv2.findEssentialMat(p1, p0, k, cv2.RANSAC, 0.999, 1.0)
            if e is not None and e.shape == (3, 3):
                _, r, t, _ = cv2.recoverPose(e, p1, p0, k, mask=mask)
                # recoverPose(E, points1, points2) gives cam2_from_cam1; with points1 = cur
                # and points2 = prev that is prev_from_cur.
                step = np.eye(4)
                step[:3, :3] = r
                step[:3, 3] = t.reshape(3) / max(np.linalg.norm(t), 1e-12)
                world_from_cam = world_from_cam @ step
        poses.append(world_from_cam.copy())
        prev, pts = cur, p1.reshape(-1, 1, 2)
        if len(pts) < 1000:
            pts = cv2.goodFeaturesToTrack(prev, 2000, 0.001, 7)
    seconds = time.perf_counter() - t0
    with out.open("w") as fh:
        for p in poses:
            fh.write(" ".join(f"{v:.9e}" for v in p[:3, :].reshape(-1)) + "\n")
    print(json.dumps({"frames": len(poses), "seconds": seconds,
                      "frames_per_second": len(poses) / seconds}))


if __name__ == "__main__":
    main()
