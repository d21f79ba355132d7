"""Tests of the tag renderer (cdprctl.perception.render): geometry against the pinhole model, photometry, degradations."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cdprctl.perception import render

W, H, F = 640, 480, 600.0


def renderer(**kw):
    return render.TagRenderer(
        fx=F, fy=F, cx=319.5, cy=239.5, width=W, height=H, tag_id=kw.pop("tag_id", 0), size_m=0.04, **kw
    )


def pose(x, y, z, rotvec=(np.pi, 0.0, 0.0)):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = [x, y, z]
    return T


def test_fronto_parallel_square_lands_on_pinhole_projection():
    # camera 0.2 m above, looking straight at it: the black square spans F*s/z = 120 px, centred on (cx, cy)
    r = renderer(background=128, supersample=4)
    f = r.render(pose(0.0, 0.0, 0.2))
    side = F * 0.04 / 0.2
    np.testing.assert_allclose(f.center_px, [319.5, 239.5], atol=1e-9)
    np.testing.assert_allclose(f.corners_px[1] - f.corners_px[0], [side, 0.0], atol=1e-9)  # top edge, left→right
    # the outer black border: a row through the middle is black from u0 to u1 and white (quiet zone) just outside
    row = f.image[240].astype(int)
    u0, u1 = 319.5 - side / 2, 319.5 + side / 2
    assert row[int(np.ceil(u0)) + 1] < 30 and row[int(np.floor(u1)) - 1] < 30
    assert row[int(np.floor(u0)) - 3] > 225 and row[int(np.ceil(u1)) + 3] > 225
    assert f.image[5, 5] == 128  # background outside the quiet zone


def test_edge_is_area_sampled_at_the_true_subpixel_position():
    # a vertical edge at u = e covers pixel round(e) by a fraction: the grey level says where the edge is
    r = renderer(supersample=8)
    T = pose(0.0013, 0.0, 0.25)
    f = r.render(T)
    u_left = f.corners_px[0, 0]
    col = int(np.floor(u_left + 0.5))  # the pixel containing the edge
    v = int(round(f.center_px[1]))
    black_fraction = (col + 0.5) - u_left  # part of the pixel right of the edge (inside the black square)
    expected = 255 * (1 - black_fraction)
    assert abs(float(f.image[v, col]) - expected) < 255 / 8 + 2


def test_rendered_tag_decodes_with_its_id_and_corner_order():
    r = renderer(tag_id=17)
    T = pose(0.01, -0.005, 0.3, rotvec=Rotation.from_euler("XYZ", [180 + 20, 10, 35], degrees=True).as_rotvec())
    f = r.render(T)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11), params)
    corners, ids, _ = det.detectMarkers(f.image)
    assert ids is not None and ids.ravel().tolist() == [17]
    np.testing.assert_allclose(corners[0].reshape(4, 2), f.corners_px, atol=0.25)


def test_blur_and_noise_are_seeded_and_change_the_image():
    r = renderer()
    T = pose(0.0, 0.0, 0.3)
    clean = r.render(T).image
    a = r.render(T, blur_px=1.0, noise=3.0, rng=np.random.default_rng(5)).image
    b = r.render(T, blur_px=1.0, noise=3.0, rng=np.random.default_rng(5)).image
    assert np.array_equal(a, b)
    diff = a.astype(float) - clean.astype(float)
    flat = diff[:40, :40]  # background only: pure noise
    assert 2.5 < flat.std() < 3.5
    blurred = r.render(T, blur_px=2.0).image
    assert np.abs(np.diff(blurred[240].astype(float))).max() < np.abs(np.diff(clean[240].astype(float))).max()


def test_behind_camera_is_an_error_and_out_of_frame_is_clipped():
    r = renderer()
    with pytest.raises(ValueError):
        r.render(pose(0.0, 0.0, -0.2))
    f = r.render(pose(0.5, 0.0, 0.3))  # far to the right: not in the frame at all
    assert (f.image == 128).all()


def test_look_at_pose_has_the_requested_tilt_and_distance():
    T = render.look_at_pose(0.3, tilt_deg=40, azimuth_deg=30, roll_deg=10)
    np.testing.assert_allclose(np.linalg.norm(T[:3, 3]), 0.3)
    n_cam = T[:3, 2]  # tag normal in the camera frame, toward the camera
    assert np.degrees(np.arccos(-n_cam[2])) == pytest.approx(40, abs=1e-9)


def test_project_equals_opencv_project_points():
    """The renderer's pinhole projection, the ground truth of the vision tests, against cv2.projectPoints."""
    rng = np.random.default_rng(4)
    K = render.camera_matrix(600.0, 610.0, 319.5, 239.5)
    for _ in range(20):
        cTo = np.eye(4)
        cTo[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) * 0.5).as_matrix()
        cTo[:3, 3] = [rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), rng.uniform(0.1, 0.6)]
        pts = rng.uniform(-0.03, 0.03, (12, 3))
        rvec, _ = cv2.Rodrigues(cTo[:3, :3])
        ref, _ = cv2.projectPoints(pts, rvec, cTo[:3, 3], K, np.zeros(5))
        np.testing.assert_allclose(render.project(K, cTo, pts), ref[:, 0, :], atol=1e-9)
