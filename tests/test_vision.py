"""Tests of the tag pipeline (cdprctl.perception.vision) against ground truth: corner convention, pose accuracy of
every detector on rendered frames, IPPE ambiguity, several tags, no tag, distortion, calibration, and the
closed loop with rendered images.

Ground truth comes from cdprctl.perception.render (exact projected corners of the rendered tag) and from
OpenCV's projectPoints; errors are computed here with numpy.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cdprctl.perception import render, vision
from cdprctl.perception import vision_accuracy as va

K = render.camera_matrix(600.0, 600.0, 319.5, 239.5)
ARUCO = [d for d in vision.DETECTORS if d != "pupil"]


def has_pupil() -> bool:
    try:
        import pupil_apriltags  # noqa: F401
    except ImportError:
        return False
    return True


def detectors_available():
    return ARUCO + (["pupil"] if has_pupil() else [])


def rot_err_deg(Ra, Rb):
    return math.degrees(Rotation.from_matrix(Ra.T @ Rb).magnitude())


@pytest.fixture(scope="module")
def frames():
    return va.scene(40, seed=11)


# ----------------------------------------------------------- corner convention


def mean_offset(method: str, frames, correct: bool) -> np.ndarray:
    det = vision.TagDetector(method, correct_offset=correct)
    offs = []
    for f in frames:
        d = [x for x in det.detect(f.image) if x.tag_id == 0]
        if d:
            offs.append((d[0].corners - f.corners_px).mean(0))
    assert len(offs) >= 0.9 * len(frames)
    return np.mean(offs, axis=0)


def test_half_pixel_convention_is_measured_and_corrected(frames):
    """OpenCV's own refinements are on the pixel-centre convention; AprilTag's code is about +0.5 px off."""
    raw_subpix = mean_offset("aruco-subpix", frames, correct=False)
    raw_april = mean_offset("aruco-apriltag", frames, correct=False)
    assert np.all(np.abs(raw_subpix) < 0.05)
    assert np.all((raw_april > 0.25) & (raw_april < 0.55))
    for m in detectors_available():
        assert np.all(np.abs(mean_offset(m, frames, correct=True)) < 0.06), m


def test_pupil_corners_are_half_a_pixel_off_before_correction(frames):
    pytest.importorskip("pupil_apriltags")
    raw = mean_offset("pupil", frames, correct=False)
    np.testing.assert_allclose(raw, [0.5, 0.5], atol=0.04)
    np.testing.assert_allclose(vision.CORNER_OFFSET_PX["pupil"], raw, atol=0.04)


# ----------------------------------------------------------------- accuracy

# p95 bounds from docs/vision.md's measurements with margin: they fail if a convention (offset,
# corner order, frame) breaks, which costs millimetres to centimetres
BOUNDS = {  # detector: (t_p95_mm, r_p95_deg)
    "aruco-none": (25.0, 15.0),
    "aruco-subpix": (10.0, 2.5),
    "aruco-contour": (20.0, 2.5),
    "aruco-apriltag": (4.0, 2.0),
    "pupil": (2.0, 1.0),
}


@pytest.mark.parametrize("method", vision.DETECTORS)
def test_pose_accuracy_against_ground_truth(method, frames):
    if method == "pupil":
        pytest.importorskip("pupil_apriltags")
    s = va.evaluate(method, frames)
    row = s.row()
    assert row["detected"] >= 0.95
    t95, r95 = BOUNDS[method]
    assert row["t_p95_mm"] < t95 and row["r_p95_deg"] < r95, row


def test_target_accuracy_at_0_3_m():
    """The shipped default meets the issue's target: translation error p95 <= 2 mm at 0.3 m."""
    if vision.DEFAULT_DETECTOR == "pupil":
        pytest.importorskip("pupil_apriltags")
    s = va.evaluate(vision.DEFAULT_DETECTOR, va.scene(30, seed=3, distance_m=(0.3, 0.3)))
    assert s.detected == 30 and np.percentile(s.t_err_mm, 95) <= 2.0


def test_tag_frame_and_centre_follow_the_conventions():
    """z of the tag frame points at the camera; the centre is the projection of the tag origin."""
    T = render.look_at_pose(0.25, tilt_deg=25, azimuth_deg=70, roll_deg=-40, offset_xy=(0.02, -0.01))
    f = render.TagRenderer(fx=600, fy=600, cx=319.5, cy=239.5, width=640, height=480).render(T)
    est = vision.TagPoseEstimator(K, np.zeros(0), 0.04, 0, vision.TagDetector("aruco-subpix"))
    m = est.observe(f.image).measurement
    assert m.cTo[:3, 2] @ m.cTo[:3, 3] < 0  # tag normal toward the camera
    assert rot_err_deg(m.cTo[:3, :3], T[:3, :3]) < 1.0
    np.testing.assert_allclose(m.center_xy, T[:2, 3] / T[2, 3], atol=3e-4)
    np.testing.assert_allclose(m.center_px, K[:2, :2] @ (T[:2, 3] / T[2, 3]) + K[:2, 2], atol=0.2)


# ------------------------------------------------------ IPPE's two solutions


def ambiguous_case():
    """A far, nearly fronto-parallel tag with corner noise for which the lower-error IPPE pose is wrong."""
    rng = np.random.default_rng(0)
    obj = vision.object_points(0.04)
    for _ in range(500):
        T = render.look_at_pose(0.6, tilt_deg=rng.uniform(3, 12), azimuth_deg=rng.uniform(0, 360))
        corners = render.project(K, T, obj) + rng.normal(0, 0.3, (4, 2))
        n, rv, tv, err = cv2.solvePnPGeneric(obj, corners.reshape(4, 1, 2), K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        if n != 2:
            continue
        lo, hi = (0, 1) if err[0] <= err[1] else (1, 0)
        R_lo, R_hi = cv2.Rodrigues(rv[lo])[0], cv2.Rodrigues(rv[hi])[0]
        if rot_err_deg(R_lo, T[:3, :3]) > 8.0 and rot_err_deg(R_hi, T[:3, :3]) < 4.0:
            return T, corners
    pytest.fail("no ambiguous case found")


def test_ippe_keeps_the_solution_consistent_with_the_previous_frame():
    T, corners = ambiguous_case()
    est = vision.TagPoseEstimator(K, np.zeros(0), 0.04, 0)
    det = vision.Detection(0, corners)
    alone = est.pose(det, t=1.0)
    assert rot_err_deg(alone.measurement.cTo[:3, :3], T[:3, :3]) > 5.0  # lower error, wrong pose
    assert alone.reprojection_error_px <= alone.alternative_error_px
    est.reset()
    # the previous frame saw the true pose (slightly perturbed): continuity picks the right one
    est.pose(vision.Detection(0, render.project(K, T, vision.object_points(0.04))), t=0.95)
    kept = est.pose(det, t=1.0)
    assert rot_err_deg(kept.measurement.cTo[:3, :3], T[:3, :3]) < 4.0
    # a previous pose older than PREVIOUS_POSE_MAX_AGE_S no longer counts
    est.reset()
    est.pose(vision.Detection(0, render.project(K, T, vision.object_points(0.04))), t=0.0)
    late = est.pose(det, t=0.0 + vision.PREVIOUS_POSE_MAX_AGE_S + 0.1)
    assert rot_err_deg(late.measurement.cTo[:3, :3], T[:3, :3]) > 5.0


# -------------------------------------------------------- several tags, none


def two_tag_image():
    r3 = render.TagRenderer(fx=600, fy=600, cx=319.5, cy=239.5, width=640, height=480, tag_id=3, background=255)
    r8 = render.TagRenderer(fx=600, fy=600, cx=319.5, cy=239.5, width=640, height=480, tag_id=8, background=255)
    T3 = render.look_at_pose(0.3, 10, 0, 0, offset_xy=(-0.06, 0.0))
    T8 = render.look_at_pose(0.35, 20, 90, 30, offset_xy=(0.07, 0.02))
    img = np.minimum(r3.render(T3).image, r8.render(T8).image)
    return img, T3, T8


@pytest.mark.parametrize("method", detectors_available())
def test_several_tags_are_chosen_by_id(method):
    img, T3, T8 = two_tag_image()
    for tag_id, T in ((3, T3), (8, T8)):
        est = vision.TagPoseEstimator(K, np.zeros(0), 0.04, tag_id, vision.TagDetector(method))
        m = est.observe(img).measurement
        assert m.tag_id == tag_id
        assert np.linalg.norm(m.cTo[:3, 3] - T[:3, 3]) < 0.01
    any_tag = vision.TagPoseEstimator(K, np.zeros(0), 0.04, None, vision.TagDetector(method))
    assert any_tag.observe(img).measurement.tag_id == 3
    assert [o.measurement.tag_id for o in any_tag.observe_all(img)] == [3, 8]
    assert vision.TagPoseEstimator(K, np.zeros(0), 0.04, 5, vision.TagDetector(method)).observe(img) is None


@pytest.mark.parametrize("method", detectors_available())
def test_no_tag_is_none(method):
    est = vision.TagPoseEstimator(K, np.zeros(0), 0.04, 0, vision.TagDetector(method))
    rng = np.random.default_rng(1)
    assert est.observe(np.full((480, 640), 128, np.uint8)) is None
    assert est.observe(rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)) is None


def test_distortion_is_used():
    dist = np.array([-0.25, 0.08, 0.001, -0.0005, 0.0])
    T = render.look_at_pose(0.3, 20, 45, 10, offset_xy=(0.05, 0.04))
    obj = vision.object_points(0.04)
    pts, _ = cv2.projectPoints(obj, cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], K, dist)
    det = vision.Detection(0, pts.reshape(4, 2))
    with_d = vision.TagPoseEstimator(K, dist, 0.04, 0).pose(det)
    without = vision.TagPoseEstimator(K, np.zeros(0), 0.04, 0).pose(det)
    assert np.linalg.norm(with_d.measurement.cTo[:3, 3] - T[:3, 3]) < 1e-6
    assert np.linalg.norm(without.measurement.cTo[:3, 3] - T[:3, 3]) > 1e-3
    np.testing.assert_allclose(with_d.measurement.center_xy, T[:2, 3] / T[2, 3], atol=1e-7)


def test_unknown_detector_is_rejected():
    with pytest.raises(ValueError, match="unknown detector"):
        vision.TagDetector("aruco-magic")


# -------------------------------------------------------------- calibration


def test_calibrate_recovers_a_known_camera(tmp_path):
    from cdprctl.cli.app import run_app

    Kc = render.camera_matrix(520.0, 515.0, 322.0, 236.0)
    dist = np.array([-0.12, 0.05, 0.0, 0.0, 0.0])
    rng = np.random.default_rng(4)
    for i in range(10):
        R = Rotation.from_euler("XYZ", [rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(-20, 20)], degrees=True)
        T = np.eye(4)
        T[:3, :3] = R.as_matrix()
        T[:3, 3] = R.apply([-0.1, -0.0625, 0.0]) + [0.0, 0.0, rng.uniform(0.38, 0.5)]  # board centre on the axis
        img, _ = render.render_chessboard(Kc, T, 9, 6, 0.025, 640, 480, dist=dist)
        cv2.imwrite(str(tmp_path / f"board{i:02d}.png"), img)
    out = tmp_path / "camera.yaml"
    assert run_app(["calibrate", str(tmp_path), "--board", "chessboard:9x6:0.025", "--out", str(out)]) == 0
    import yaml

    text = out.read_text()
    i = yaml.safe_load(text)["camera"]["intrinsics"]
    assert "RMS reprojection error" in text
    assert (i["width_px"], i["height_px"]) == (640, 480)
    assert i["fx"] == pytest.approx(520.0, rel=0.01) and i["fy"] == pytest.approx(515.0, rel=0.01)
    assert i["cx"] == pytest.approx(322.0, abs=3) and i["cy"] == pytest.approx(236.0, abs=3)
    assert i["distortion"][0] == pytest.approx(-0.12, abs=0.03)
    assert float(text.split("RMS reprojection error ")[1].split()[0]) < 0.3


def test_calibrate_bad_input_exits_2(tmp_path, capsys):
    from cdprctl.cli.app import run_app

    assert run_app(["calibrate", str(tmp_path / "nope.png"), "--board", "chessboard:9x6:0.025"]) == 2
    assert "no such file" in capsys.readouterr().err
    assert run_app(["calibrate", str(tmp_path), "--board", "chessboard:9:0.025"]) == 2
    assert "--board" in capsys.readouterr().err


# --------------------------------------------------------------- closed loop


@pytest.mark.slow
def test_closed_loop_with_rendered_images_converges_close_to_ideal(tmp_path):
    from cdprctl.runner import experiment
    from cdprctl.settings import config

    results = {}
    for render_on in (False, True):
        cfg = config.build(controller="tracking", perturbation="none", seed=0)
        cfg = cfg.with_adapter_settings(
            "sim",
            {
                "render": {
                    "enabled": render_on,
                    "detector": "pupil" if has_pupil() else "aruco-subpix",
                    "image_log_rate_hz": 1.0,
                }
            },
        )
        results[render_on] = experiment.run_experiment(cfg, tmp_path / f"r{int(render_on)}").metrics
    ideal, rendered = results[False], results[True]
    assert rendered["status"] == "converged" and ideal["status"] == "converged"
    assert rendered["metric_source"] == "truth"
    assert abs(rendered["image_deviation_px"]["max"] - ideal["image_deviation_px"]["max"]) < 1.0
    assert abs(rendered["camera_deviation_m"]["max"] - ideal["camera_deviation_m"]["max"]) < 0.003
    assert abs(rendered["iterations"] - ideal["iterations"]) <= 0.25 * ideal["iterations"]
    from cdprctl.runlog import read_messages

    msgs = read_messages(tmp_path / "r1" / "log.mcap")
    assert msgs["/camera/image"] and msgs["/camera/image"][0]["format"] == "jpeg"
    assert len(msgs["/camera/annotations"]) == len(msgs["/camera/image"])


def test_calibrate_with_a_charuco_board_recovers_a_known_camera(tmp_path):
    from cdprctl.cli.app import run_app

    cols, rows, square, marker, ppsq = 7, 5, 0.04, 0.03, 60
    board = cv2.aruco.CharucoBoard(
        (cols, rows), square, marker, cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    )
    flat = board.generateImage((cols * ppsq, rows * ppsq), marginSize=0, borderBits=1)
    m = square / ppsq  # board image pixel centre (i, j) -> board frame ((i + ½) m, (j + ½) m, 0), y down
    A = np.array([[m, 0.0, 0.5 * m], [0.0, m, 0.5 * m], [0.0, 0.0, 1.0]])
    Kc = render.camera_matrix(520.0, 515.0, 322.0, 236.0)
    s = 3
    S = np.array([[s, 0.0, 0.5 * s - 0.5], [0.0, s, 0.5 * s - 0.5], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(4)
    for i in range(10):
        R = Rotation.from_euler("XYZ", [rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(-20, 20)], degrees=True)
        T = np.eye(4)
        T[:3, :3] = R.as_matrix()
        T[:3, 3] = R.apply([-cols * square / 2, -rows * square / 2, 0.0]) + [0.0, 0.0, rng.uniform(0.45, 0.55)]
        H = Kc @ np.column_stack([T[:3, 0], T[:3, 1], T[:3, 3]]) @ A
        big = cv2.warpPerspective(
            flat, S @ H, (640 * s, 480 * s), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=255
        )
        cv2.imwrite(str(tmp_path / f"charuco{i:02d}.png"), cv2.resize(big, (640, 480), interpolation=cv2.INTER_AREA))
    out = tmp_path / "camera.yaml"
    assert (
        run_app(["calibrate", str(tmp_path), "--board", f"charuco:{cols}x{rows}:{square}:{marker}", "--out", str(out)])
        == 0
    )
    import yaml

    text = out.read_text()
    i = yaml.safe_load(text)["camera"]["intrinsics"]
    assert i["fx"] == pytest.approx(520.0, rel=0.01) and i["fy"] == pytest.approx(515.0, rel=0.01)
    assert i["cx"] == pytest.approx(322.0, abs=3) and i["cy"] == pytest.approx(236.0, abs=3)
    assert float(text.split("RMS reprojection error ")[1].split()[0]) < 0.3


def test_ippe_drops_the_previous_frames_solution_when_it_no_longer_fits():
    """Continuity loses when the solution nearest the previous pose reprojects far worse than the other."""
    T = render.look_at_pose(0.3, 35, 60)
    obj = vision.object_points(0.04)
    corners = render.project(K, T, obj)  # noise-free: the true pose reprojects to ~0 px
    _, rvecs, tvecs, errs = cv2.solvePnPGeneric(obj, corners.reshape(4, 1, 2), K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    wrong = int(np.argmax(np.ravel(errs)))
    assert np.ravel(errs)[wrong] > 1.0
    W = np.eye(4)
    W[:3, :3], W[:3, 3] = cv2.Rodrigues(rvecs[wrong])[0], np.ravel(tvecs[wrong])
    est = vision.TagPoseEstimator(K, np.zeros(0), 0.04, 0)
    first = est.pose(vision.Detection(0, render.project(K, W, obj)), t=0.0)  # a frame of the twin pose
    assert rot_err_deg(first.measurement.cTo[:3, :3], W[:3, :3]) < 1.0
    now = est.pose(vision.Detection(0, corners), t=0.05)
    assert rot_err_deg(now.measurement.cTo[:3, :3], T[:3, :3]) < 0.5
    assert now.reprojection_error_px < 0.01
