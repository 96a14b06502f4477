"""Step lengths of a KITTI sequence measured from its stereo pair, against its ground truth.

A cross-check of the ground truth, independent of flowloop: for each pair of frames (i, i + step)
the left image's corners (goodFeaturesToTrack) get their depth from OpenCV's semi-global stereo
matcher (disparities of at least --min-disparity px, i.e. near points), are tracked into frame
i + step by LK, and solvePnPRansac gives the motion; its length is the stereo step. Printed per
pair with the ground truth's step and their ratio, then the path-length ratio of ranges of
frames.

On ../shared/data/kitti/00-first100 the ground truth's first 14 frames move at a constant
0.86 m per frame while the stereo steps grow from 0.68 to 0.86 m (the car accelerates); from
frame 14 on the two agree within about 2 %.

    python benches/kitti_stereo_steps.py ../shared/data/kitti/00-first100 [--step 2]

Needs numpy and opencv-python-headless (benches/vo_vs_opencv.sh installs them).
"""

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np


def read_calib(path):
    rows = {}
    for line in path.read_text().splitlines():
        if ":" in line:
            key, values = line.split(":", 1)
            rows[key.strip()] = np.array([float(v) for v in values.split()])
    p0 = rows["P0"].reshape(3, 4)
    p1 = rows["P1"].reshape(3, 4)
    return p0[:, :3], -p1[0, 3] / p1[0, 0]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sequence", type=Path)
    ap.add_argument("--step", type=int, default=2, help="frames between the two of a pair")
    ap.add_argument("--min-disparity", type=float, default=15.0)
    args = ap.parse_args()
    seq = args.sequence
    k, baseline = read_calib(seq / "calib.txt")
    f = k[0, 0]
    gt = np.loadtxt(seq / "poses.txt").reshape(-1, 3, 4)
    n = len(gt)

    def image(i, cam):
        path = seq / f"image_{cam}" / f"{i:06d}.png"
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if img is None:
            sys.exit(f"{path}: cannot be read")
        return img

    def world_from_cam(i):
        m = np.eye(4)
        m[:3] = gt[i]
        return m

    sgbm = cv2.StereoSGBM_create(
        0, 128, 5, P1=200, P2=800, uniquenessRatio=10, speckleWindowSize=100, speckleRange=2
    )
    print("pair      stereo_m  gt_m    ratio  pnp_inliers")
    steps = []
    for i in range(0, n - args.step, args.step):
        j = i + args.step
        left = image(i, 0)
        disp = sgbm.compute(left, image(i, 1)).astype(np.float32) / 16.0
        p0 = cv2.goodFeaturesToTrack(left, 3000, 0.001, 7)
        p1, status, _ = cv2.calcOpticalFlowPyrLK(
            left, image(j, 0), p0, None, winSize=(21, 21), maxLevel=3
        )
        ok = status[:, 0] == 1
        p0, p1 = p0[ok, 0], p1[ok, 0]
        d = disp[p0[:, 1].astype(int), p0[:, 0].astype(int)]
        near = d > args.min_disparity
        z = baseline * f / d[near]
        obj = np.stack(
            [(p0[near, 0] - k[0, 2]) / f * z, (p0[near, 1] - k[1, 2]) / k[1, 1] * z, z], 1
        )
        found, _, t, inliers = cv2.solvePnPRansac(
            obj, p1[near], k, None, reprojectionError=1.0, iterationsCount=500
        )
        truth = np.linalg.norm((np.linalg.inv(world_from_cam(j)) @ world_from_cam(i))[:3, 3])
        if not found or inliers is None:
            print(f"{i:3d}-{j:3d}  no pose")
            continue
        s = float(np.linalg.norm(t))
        steps.append((i, j, s, truth))
        print(f"{i:3d}-{j:3d}   {s:7.3f}  {truth:6.3f}  {s / truth:6.3f}  {len(inliers)}")

    def ratio(lo, hi):
        sel = [(s, t) for i, j, s, t in steps if i >= lo and j <= hi]
        if not sel:
            return float("nan")
        return sum(s for s, _ in sel) / sum(t for _, t in sel)

    print(f"path length, stereo / ground truth: frames 0-10 {ratio(0, 10):.3f}, "
          f"frames 14-{n - 1} {ratio(14, n - 1):.3f}")


if __name__ == "__main__":
    main()
