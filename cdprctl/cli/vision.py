"""``cdprctl detect`` and ``cdprctl calibrate``, and the ``--render`` option of ``cdprctl run``.

Only typer and the standard library at module level: OpenCV loads inside the commands.
"""

from __future__ import annotations

import csv
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any

import typer

from .options import ReplaceOpt, RobotOpt

DETECTOR_NAMES = "aruco-none|aruco-subpix|aruco-contour|aruco-apriltag|pupil"

RenderOpt = Annotated[
    bool,
    typer.Option(
        "--render",
        help="Simulation: render the tag from the true pose and run the real detector "
        "in the loop (sets the sim adapter's render.enabled).",
    ),
]

CSV_COLUMNS = [
    "frame",
    "tag_id",
    "center_u",
    "center_v",
    "x",
    "y",
    "z",
    "qx",
    "qy",
    "qz",
    "qw",
    "reprojection_error_px",
]


def apply_render(cfg: Any, render: bool) -> Any:
    """The built run config with rendered-image simulation switched on (the sim adapter only)."""
    if not render:
        return cfg
    from ..errors import InputError

    sim = cfg.adapter_config()
    if getattr(sim, "kind", None) != "sim":
        raise InputError(
            f"--render needs a simulated backend (adapter '{cfg.adapter}' is not kind sim)", field="--render"
        )
    return cfg.with_adapter_settings(cfg.adapter, {"render": {**sim.render.model_dump(mode="json"), "enabled": True}})


def _iter_frames(
    source: str, fourcc: str | None, size: tuple[int, int] | None, fps: float | None
) -> Iterator[tuple[int, Any]]:
    """(frame number, image) of an image folder (sorted files), a video file or a camera."""
    import cv2

    from ..errors import InputError
    from ..perception.calibration import IMAGE_SUFFIXES

    p = Path(source)
    if p.is_dir():
        if fourcc is not None:
            raise InputError("applies to cameras and video files, not to an image folder", field="--fourcc")
        files = sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise InputError("no image files in this folder", file=source)
        for k, f in enumerate(files):
            img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise InputError("not an image file OpenCV can read", file=f)
            if size is not None and (img.shape[1], img.shape[0]) != size:
                raise InputError(
                    f"image is {img.shape[1]}x{img.shape[0]}, not the {size[0]}x{size[1]} of --size", file=f
                )
            yield k, img
        return
    from cdprctl_adapters.v4l.camera import fourcc_str, open_capture

    cap, device = open_capture(
        source, fourcc=fourcc, width=size[0] if size else None, height=size[1] if size else None, fps=fps
    )
    if not device:  # a file: its format is what it is; a request it does not meet is reported, not ignored
        problems = []
        got_fourcc = fourcc_str(cap.get(cv2.CAP_PROP_FOURCC))
        if fourcc is not None and got_fourcc.upper() != fourcc.upper():
            problems.append(f"its codec is {got_fourcc!r}, not the {fourcc!r} of --fourcc")
        got_fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        if fps is not None and abs(got_fps - fps) > 0.01 * fps:
            problems.append(f"it is {got_fps:g} fps, not the {fps:g} of --fps")
        if problems:
            cap.release()
            raise InputError("; ".join(problems) + " (leave the option out to take the file as it is)", file=source)
    try:
        k = 0
        while True:
            ok, img = cap.read()
            if not ok or img is None:
                if k == 0:
                    raise InputError("opens but yields no frame (not a video OpenCV can decode?)", file=source)
                return
            yield k, img
            k += 1
    finally:
        cap.release()


def _chain(first: Any, rest: Iterator[Any]) -> Iterator[Any]:
    """``first`` (unless None), then everything of ``rest``."""
    if first is not None:
        yield first
    yield from rest


def detect(
    source: Annotated[
        str,
        typer.Argument(
            metavar="SOURCE", help="Camera (/dev/videoN, /dev/v4l/by-id/…, index), video file or image folder."
        ),
    ],
    intrinsics: Annotated[
        str | None,
        typer.Option(
            "--intrinsics",
            metavar="FX,FY,CX,CY",
            help="Pinhole intrinsics (px). Default: the robot profile's (with its distortion).",
        ),
    ] = None,
    tag_size: Annotated[
        float | None,
        typer.Option("--tag-size", metavar="M", help="Black-square side (m). Default: the robot profile's."),
    ] = None,
    tag_id: Annotated[
        int | None, typer.Option("--tag-id", metavar="N", help="Only this tag id. Default: every tag.")
    ] = None,
    detector: Annotated[
        str, typer.Option("--detector", metavar=DETECTOR_NAMES, help="Tag detector (docs/vision.md compares them).")
    ] = "pupil",
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o", metavar="FILE.csv", help="Write the CSV here instead of standard output."),
    ] = None,
    frames: Annotated[
        int | None,
        typer.Option(
            "--frames", "-n", metavar="N", min=1, help="Stop after N frames (a camera runs until Ctrl-C otherwise)."
        ),
    ] = None,
    size: Annotated[
        str | None,
        typer.Option(
            "--size",
            metavar="WxH",
            help="Frame size to request from a camera; checked against a video file's or every image of a folder.",
        ),
    ] = None,
    fourcc: Annotated[
        str | None,
        typer.Option(
            "--fourcc",
            metavar="CODE",
            help="Pixel format to request from a camera, e.g. MJPG; checked against a video file's codec.",
        ),
    ] = None,
    fps: Annotated[
        float | None,
        typer.Option(
            "--fps",
            metavar="HZ",
            help="Frame rate to request from a camera; checked against a video file's; the frame times of an image folder (30 Hz without it).",
        ),
    ] = None,
    robot: RobotOpt = None,
    force: ReplaceOpt = False,
) -> None:
    """Detect AprilTags (36h11) and their poses, one CSV row per tag and frame.

    Columns: frame, tag_id, center_u, center_v (px), x, y, z (m), qx, qy, qz, qw
    (tag pose in the camera frame, z out of the tag toward the camera),
    reprojection_error_px. A summary goes to standard error.
    """
    import numpy as np

    from ..errors import InputError
    from ..geometry.se3 import quaternion_xyzw
    from ..outputs import check_file_target, record
    from ..perception import vision
    from ..settings.config import load_option
    from ..settings.profiles import load_robot

    if out is not None:
        check_file_target(out, force=force)
    if detector not in vision.DETECTORS:
        raise InputError(f"unknown detector '{detector}' (one of {', '.join(vision.DETECTORS)})", field="--detector")
    prof = load_option(load_robot, robot or "acrobot", "--robot")
    k = prof.camera.intrinsics
    if intrinsics is not None:
        try:
            fx, fy, cx, cy = vision.parse_intrinsics(intrinsics)
        except ValueError as exc:
            raise InputError(str(exc), field="--intrinsics") from None
        K, dist = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]), np.zeros(0)
    else:
        K, dist = np.array([[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy], [0.0, 0.0, 1.0]]), np.asarray(k.distortion, float)
    if tag_size is not None and not tag_size > 0:
        raise InputError("must be positive", field="--tag-size")
    wh = None
    if size is not None:
        try:
            w, h = (int(v) for v in size.lower().split("x"))
            wh = (w, h)
        except ValueError:
            raise InputError(f"'{size}' is not WxH, e.g. 640x480", field="--size") from None
    try:
        det = vision.TagDetector(detector)
    except ImportError as exc:
        raise InputError(str(exc), field="--detector") from None
    est = vision.TagPoseEstimator(K, dist, tag_size or prof.tag.size_m, tag_id, det)

    n_frames = n_rows = 0
    warned = intrinsics is not None
    frames_it = _iter_frames(source, fourcc, wh, fps)
    try:
        first = next(frames_it)  # opens the source: its errors come before any output
    except StopIteration:
        first = None
    # "x": a file that appeared since the check is not replaced; with --force the check found it cdprctl's
    try:
        fh = open(out, "w" if force else "x", newline="", encoding="utf-8") if out is not None else sys.stdout
    except FileExistsError:
        raise InputError(
            "was created meanwhile by another process: nothing replaced", file=out, field="--out"
        ) from None
    try:
        writer = csv.writer(fh)
        writer.writerow(CSV_COLUMNS)
        for n, img in _chain(first, frames_it):
            if not warned and (img.shape[1], img.shape[0]) != (k.width_px, k.height_px):
                sys.stderr.write(
                    f"cdprctl: warning: frames are {img.shape[1]}x{img.shape[0]}, the profile's "
                    f"intrinsics are for {k.width_px}x{k.height_px}: give --intrinsics\n"
                )
                warned = True
            n_frames += 1
            # frames are a sequence at `fps` (default 30 Hz): consecutive ones resolve IPPE's ambiguity together
            for o in est.observe_all(img, n / (fps or 30.0)):
                m = o.measurement
                q = quaternion_xyzw(m.cTo[:3, :3])
                writer.writerow(
                    [
                        n,
                        m.tag_id,
                        f"{m.center_px[0]:.4f}",
                        f"{m.center_px[1]:.4f}",
                        *(f"{v:.6f}" for v in m.cTo[:3, 3]),
                        *(f"{v:.8f}" for v in q),
                        f"{o.reprojection_error_px:.4f}",
                    ]
                )
                n_rows += 1
            if frames is not None and n_frames >= frames:
                break
    finally:
        if out is not None:
            fh.close()
            record([out])
    sys.stderr.write(f"cdprctl: {n_frames} frames, {n_rows} tag detections" + (f" -> {out}" if out else "") + "\n")


def calibrate(
    images: Annotated[list[str], typer.Argument(metavar="IMAGE", help="Image files or folders of images.")],
    board: Annotated[
        str,
        typer.Option(
            "--board",
            "-b",
            metavar="SPEC",
            help="chessboard:COLSxROWS:SQUARE (inner corners, m) or charuco:COLSxROWS:SQUARE:MARKER[:DICT] (squares, m).",
        ),
    ],
    out: Annotated[
        Path | None,
        typer.Option(
            "--out", "-o", metavar="FILE.yaml", help="Write the camera profile section (camera.intrinsics) here."
        ),
    ] = None,
    force: ReplaceOpt = False,
) -> None:
    """Calibrate a camera: intrinsics and distortion from board images, RMS reprojection error reported.

    The result is a camera profile section (camera.intrinsics: width_px,
    height_px, fx, fy, cx, cy, distortion k1 k2 p1 p2 k3) to paste into a robot profile.
    """
    import yaml

    from ..errors import InputError
    from ..outputs import check_file_target, write_file
    from ..perception.calibration import calibrate as run_calibration
    from ..perception.calibration import expand_images, parse_board

    if out is not None:
        check_file_target(out, force=force)
    try:
        b = parse_board(board)
    except ValueError as exc:
        raise InputError(str(exc), field="--board") from None
    for p in expand_images(images):
        if not p.is_file():
            raise InputError("no such file", file=p)
    try:
        cal = run_calibration(images, b)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    text = (
        f"# cdprctl calibrate: {len(cal.used)} images, board {board}, "
        f"RMS reprojection error {cal.rms_px:.4f} px\n" + yaml.safe_dump(cal.profile_section(), sort_keys=False)
    )
    if out is not None:
        write_file(out, text, force=force)
    else:
        typer.echo(text, nl=False)
    i = cal.profile_section()["camera"]["intrinsics"]
    sys.stderr.write(
        f"cdprctl: board found in {len(cal.used)} of {len(cal.used) + len(cal.rejected)} images; "
        f"RMS reprojection error {cal.rms_px:.4f} px (worst view {max(cal.per_view_px):.4f} px); "
        f"fx {i['fx']:.2f} fy {i['fy']:.2f} cx {i['cx']:.2f} cy {i['cy']:.2f}" + (f" -> {out}" if out else "") + "\n"
    )


def examples(
    out: Annotated[Path, typer.Option("--out", "-o", metavar="DIR", help="Folder to write (created).")] = Path(
        "examples"
    ),
    robot: RobotOpt = None,
    force: Annotated[bool, typer.Option("--force", "-f", help="Write into DIR even if it is not empty.")] = False,
) -> None:
    """Write example inputs for 'cdprctl detect' and 'cdprctl calibrate', rendered with their ground truth.

    DIR gets tag.avi (the robot profile's tag along a 2 s approach, its camera's
    intrinsics), frames/*.png (five of those frames), tag_truth.csv (the true
    tag pose of every frame), board/*.png (twelve chessboard views, 9x6 inner
    corners, 25 mm, through a distorting lens) and board_truth.yaml (that
    camera). The commands to try them are printed.
    """
    from ..errors import InputError
    from ..perception.examples import write_examples
    from ..settings.config import load_option
    from ..settings.profiles import load_robot

    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not force)):
        raise InputError("exists and is not an empty folder; use --force to write into it", file=out, field="--out")
    prof = load_option(load_robot, robot or "acrobot", "--robot")
    ex = write_examples(out, prof)
    typer.echo(f"wrote {ex.video}, {len(ex.frames)} frames in {out / 'frames'}, {ex.tag_truth}")
    typer.echo(f"wrote {len(ex.boards)} board images in {out / 'board'}, {ex.board_truth}")
    typer.echo("try:")
    typer.echo(f"  cdprctl detect {ex.video} --out tags.csv          # compare with {ex.tag_truth}")
    typer.echo(f"  cdprctl detect {out / 'frames'}")
    typer.echo(f"  cdprctl calibrate {out / 'board'} --board {ex.board_option} --out camera.yaml")
