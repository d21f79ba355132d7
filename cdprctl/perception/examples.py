"""Example inputs for ``cdprctl detect`` and ``cdprctl calibrate``, rendered with their ground truth.

:func:`write_examples` writes, for a user without a camera:

- ``tag.avi``: the robot profile's tag seen by its camera (intrinsics, tag
  id and size of the profile) along a short approach, MJPG at 20 Hz;
- ``frames/frame_NN.png``: a few of those frames as images;
- ``tag_truth.csv``: the true tag pose of every frame (camera frame, m and
  quaternion x, y, z, w), the columns ``detect`` writes;
- ``board/board_NN.png``: views of a 9×6 chessboard (25 mm squares) from a
  camera with known distortion;
- ``board_truth.yaml``: that camera's intrinsics and distortion, which
  ``calibrate`` should find.

Everything is rendered (:mod:`cdprctl.perception.render`) from a fixed list of
poses: the same files every time.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..geometry.se3 import quaternion_xyzw
from ..settings.profiles import RobotProfile
from . import render

__all__ = ["BOARD", "BOARD_DISTORTION", "Examples", "tag_poses", "write_examples"]

#: The chessboard of the examples: inner corners (cols, rows) and square side (m); ``calibrate --board`` text.
BOARD = (9, 6, 0.025)
#: The distortion (OpenCV k1, k2, p1, p2, k3) of the camera that sees the board.
BOARD_DISTORTION = (-0.12, 0.05, 0.0, 0.0, 0.0)
FPS = 20.0


@dataclass
class Examples:
    """What :func:`write_examples` wrote."""

    video: Path
    frames: list[Path]
    tag_truth: Path
    boards: list[Path]
    board_truth: Path

    @property
    def board_option(self) -> str:
        """The ``--board`` value for ``cdprctl calibrate`` on the board images."""
        cols, rows, square = BOARD
        return f"chessboard:{cols}x{rows}:{square:g}"


def tag_poses(n: int = 40) -> list[np.ndarray]:
    """Camera-to-tag poses of a short approach: from 0.35 m, tilted and off-axis, to 0.12 m above the tag."""
    out = []
    for i in range(n):
        a = i / max(n - 1, 1)
        out.append(
            render.look_at_pose(
                0.35 - 0.23 * a,
                tilt_deg=25.0 * (1 - a),
                azimuth_deg=40.0,
                roll_deg=15.0 * math.sin(math.pi * a),
                offset_xy=(0.03 * (1 - a), -0.02 * (1 - a)),
            )
        )
    return out


def _board_poses() -> list[np.ndarray]:
    """Twelve views of the board: tilted up to 35° toward various sides, 0.3–0.45 m away, the board centred."""
    cols, rows, square = BOARD
    centre = np.array([(cols - 1) * square / 2, (rows - 1) * square / 2, 0.0])
    poses = []
    for k in range(12):
        cTb = render.look_at_pose(
            0.30 + 0.15 * (k % 4) / 3,
            tilt_deg=[0, 20, 35, 28][k % 4],
            azimuth_deg=30.0 * k,
            roll_deg=10.0 * ((k % 3) - 1),
        )
        # look_at_pose looks at the origin: move it to the board's centre (the board frame's corner is its origin)
        cTb[:3, 3] -= cTb[:3, :3] @ centre
        poses.append(cTb)
    return poses


def write_examples(out: Path, robot: RobotProfile, frames: int = 40, images: int = 5) -> Examples:
    """Write the example video, frames, boards and their truths into ``out`` (created)."""
    import cv2

    k = robot.camera.intrinsics
    r = render.TagRenderer.for_robot(robot)
    out.mkdir(parents=True, exist_ok=True)
    (out / "frames").mkdir(exist_ok=True)
    (out / "board").mkdir(exist_ok=True)
    rng = np.random.default_rng(0)
    video = out / "tag.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter.fourcc(*"MJPG"), FPS, (k.width_px, k.height_px))
    if not writer.isOpened():
        raise OSError(f"{video}: OpenCV cannot write MJPG video here")
    poses = tag_poses(frames)
    keep = set(np.linspace(0, len(poses) - 1, images).round().astype(int).tolist())
    frame_paths = []
    truth_rows = []
    try:
        for i, cTo in enumerate(poses):
            img = r.render(cTo, blur_px=0.5, noise=2.0, rng=rng).image
            writer.write(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
            if i in keep:
                path = out / "frames" / f"frame_{i:02d}.png"
                cv2.imwrite(str(path), img)
                frame_paths.append(path)
            truth_rows.append(
                [
                    i,
                    robot.tag.id,
                    *(f"{v:.6f}" for v in cTo[:3, 3]),
                    *(f"{v:.8f}" for v in quaternion_xyzw(cTo[:3, :3])),
                ]
            )
    finally:
        writer.release()
    tag_truth = out / "tag_truth.csv"
    with open(tag_truth, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["frame", "tag_id", "x", "y", "z", "qx", "qy", "qz", "qw"])
        w.writerows(truth_rows)

    cols, rows, square = BOARD
    K = render.camera_matrix(k.fx, k.fy, k.cx, k.cy)
    boards = []
    for i, cTb in enumerate(_board_poses()):
        img, _ = render.render_chessboard(
            K, cTb, cols, rows, square, k.width_px, k.height_px, dist=np.array(BOARD_DISTORTION)
        )
        path = out / "board" / f"board_{i:02d}.png"
        cv2.imwrite(str(path), img)
        boards.append(path)
    board_truth = out / "board_truth.yaml"
    board_truth.write_text(
        "# The camera that saw board/*.png: what 'cdprctl calibrate' should find\n"
        f"width_px: {k.width_px}\nheight_px: {k.height_px}\n"
        f"fx: {k.fx}\nfy: {k.fy}\ncx: {k.cx}\ncy: {k.cy}\n"
        f"distortion: [{', '.join(f'{v:g}' for v in BOARD_DISTORTION)}]\n",
        encoding="utf-8",
    )
    return Examples(video, frame_paths, tag_truth, boards, board_truth)
