"""Tests of the V4L camera backend (adapters/v4l) and ``cdprctl detect``: a real MJPG video through
cv2.VideoCapture, the newest-frame reader and staleness, image logging, a driver that ignores the
requested format (a fake capture), and bad input → exit code 2.
"""

from __future__ import annotations

import base64
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
from videos import write_tag_video

from cdprctl.cli.app import run_app
from cdprctl.errors import AdapterError
from cdprctl.perception import render
from cdprctl.settings.profiles import load_robot
from cdprctl_adapters.v4l import camera as v4l
from cdprctl_adapters.v4l.config import V4LConfig

N_FRAMES = 12


def truth_pose(k: int) -> np.ndarray:
    return render.look_at_pose(0.2 + 0.01 * k, tilt_deg=15, azimuth_deg=30 * k, roll_deg=5 * k)


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    """An MJPG .avi of the tag at known poses, written with cv2.VideoWriter."""
    return write_tag_video(tmp_path_factory.mktemp("video") / "tag.avi", (truth_pose(k) for k in range(N_FRAMES)))


@pytest.fixture(scope="module")
def robot():
    return load_robot("acrobot")


def test_video_file_through_videocapture_gives_true_poses(video, robot):
    cfg = V4LConfig(device=str(video), fps=40.0, detector="aruco-subpix", stale_after_s=0.2)
    cam = v4l.V4LCamera(cfg, robot.camera.intrinsics, robot.tag)
    try:
        seen = []
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and cam.reader.error is None:
            m = cam.measure()
            seq = cam._last_seq  # the frame this measurement was made from (the reader may be one ahead by now)
            if m is not None and seq not in [s for s, _ in seen]:
                seen.append((seq, m))
            time.sleep(0.01)
        assert cam.reader.error == "end of stream"
        assert len(seen) >= N_FRAMES // 2  # paced at 40 fps, polled at ~100 Hz: most frames measured
        for seq, m in seen:
            T = truth_pose(seq - 1)
            assert np.linalg.norm(m.cTo[:3, 3] - T[:3, 3]) < 0.003, seq  # JPEG costs a little accuracy
            assert np.degrees(np.arccos(np.clip((np.trace(T[:3, :3].T @ m.cTo[:3, :3]) - 1) / 2, -1, 1))) < 2.0
        ts = [m.t for _, m in seen]
        assert ts == sorted(ts)
        # after the end of the file the newest frame ages: stale, no measurement
        time.sleep(0.25)
        stale_before = cam.stale
        assert cam.measure() is None and cam.stale == stale_before + 1
    finally:
        cam.close()


class FakeLog:
    def __init__(self):
        self.channels, self.messages = {}, []

    def add_channel(self, topic, schema_name, schema):
        self.channels[topic] = schema_name

    def write(self, topic, t, msg):
        assert topic in self.channels
        self.messages.append((topic, t, msg))


def test_images_and_annotations_are_logged_at_the_configured_rate(video, robot):
    cfg = V4LConfig(device=str(video), fps=20.0, detector="aruco-subpix", image_log_rate_hz=1000.0)
    cam = v4l.V4LCamera(cfg, robot.camera.intrinsics, robot.tag)
    log = FakeLog()
    cam.attach_log(log)
    try:
        m = None
        for _ in range(50):
            m = cam.measure()
            if m is not None:
                break
            time.sleep(0.01)
        assert m is not None
    finally:
        cam.close()
    assert log.channels == {
        "/camera/image": "foxglove.CompressedImage",
        "/camera/annotations": "foxglove.ImageAnnotations",
    }
    img = [msg for topic, _, msg in log.messages if topic == "/camera/image"][0]
    ann = [msg for topic, _, msg in log.messages if topic == "/camera/annotations"][0]
    decoded = cv2.imdecode(np.frombuffer(base64.b64decode(img["data"]), np.uint8), cv2.IMREAD_GRAYSCALE)
    assert img["format"] == "jpeg" and decoded.shape == (480, 640)
    outline = next(p for p in ann["points"] if p["type"] == 2)
    centre = next(p for p in ann["points"] if p["type"] == 1)["points"][0]
    assert len(outline["points"]) == 4
    np.testing.assert_allclose([centre["x"], centre["y"]], m.center_px)


class FakeCapture:
    """A V4L2 driver that opens but ignores the requested size (and keeps YUYV)."""

    def __init__(self, *_):
        self.props = {
            cv2.CAP_PROP_FRAME_WIDTH: 1280.0,
            cv2.CAP_PROP_FRAME_HEIGHT: 720.0,
            cv2.CAP_PROP_FPS: 30.0,
            cv2.CAP_PROP_FOURCC: float(cv2.VideoWriter_fourcc(*"MJPG")),
        }
        self.released = False

    def isOpened(self):
        return True

    def set(self, prop, value):
        return True  # accepted, ignored

    def get(self, prop):
        return self.props.get(prop, 0.0)

    def read(self):
        return True, np.zeros((720, 1280, 3), np.uint8)

    def release(self):
        self.released = True


def test_frames_at_another_size_than_the_intrinsics_are_refused(video, robot):
    """A requested size (adapters.v4l.width/height) that frames match is not enough: K must be for that size."""
    from cdprctl.errors import AdapterError

    k = robot.camera.intrinsics.model_copy(update={"width_px": 1280, "height_px": 720})
    cfg = V4LConfig(
        device=str(video),
        fps=40.0,
        detector="aruco-subpix",
        width=robot.camera.intrinsics.width_px,
        height=robot.camera.intrinsics.height_px,
    )
    with pytest.raises(AdapterError, match="intrinsics are for 1280x720"):
        v4l.V4LCamera(cfg, k, robot.tag)


def test_driver_ignoring_the_requested_size_is_an_adapter_error(monkeypatch, tmp_path):
    made = []
    monkeypatch.setattr(v4l, "capture_factory", lambda *a: made.append(FakeCapture()) or made[-1])
    monkeypatch.setattr(v4l.os.path, "exists", lambda p: True)
    with pytest.raises(AdapterError, match=r"size 1280x720 instead of 640x480"):
        v4l.open_capture("/dev/video0", fourcc="MJPG", width=640, height=480, fps=30.0)
    assert made[-1].released
    with pytest.raises(AdapterError, match="format 'MJPG' instead of 'YUYV'"):
        v4l.open_capture("/dev/video0", fourcc="YUYV", width=1280, height=720)
    v4l.open_capture("/dev/video0", fourcc="MJPG", width=1280, height=720, fps=30.0)  # what it does deliver: fine


def test_detect_cli_driver_ignoring_size_exits_2(monkeypatch, capsys):
    monkeypatch.setattr(v4l, "capture_factory", lambda *a: FakeCapture())
    monkeypatch.setattr(v4l.os.path, "exists", lambda p: True)
    assert run_app(["detect", "/dev/video0", "--size", "640x480", "--frames", "1"]) == 2
    err = capsys.readouterr().err
    assert "/dev/video0" in err and "1280x720 instead of 640x480" in err and "Traceback" not in err


def test_missing_device_and_unreadable_files_exit_2(tmp_path, capsys):
    assert run_app(["detect", "/dev/video-does-not-exist"]) == 2
    assert "does not exist" in capsys.readouterr().err
    junk = tmp_path / "junk.avi"
    junk.write_bytes(b"not a video at all")
    assert run_app(["detect", str(junk)]) == 2
    assert "cannot be opened" in capsys.readouterr().err
    assert run_app(["detect", str(tmp_path / "missing.avi")]) == 2
    assert "no such file" in capsys.readouterr().err
    with pytest.raises(AdapterError, match="does not exist"):
        v4l.V4LCamera(
            V4LConfig(device="/dev/video-does-not-exist"),
            load_robot("acrobot").camera.intrinsics,
            load_robot("acrobot").tag,
        )


def test_detect_cli_on_video_and_folder_writes_true_poses(video, tmp_path):
    out = tmp_path / "det.csv"
    assert run_app(["detect", str(video), "--detector", "aruco-subpix", "--out", str(out)]) == 0
    rows = [line.split(",") for line in out.read_text().splitlines()]
    assert rows[0] == [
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
    assert [int(r[0]) for r in rows[1:]] == list(range(N_FRAMES))
    for r in rows[1:]:
        T = truth_pose(int(r[0]))
        assert np.linalg.norm(np.array(r[4:7], float) - T[:3, 3]) < 0.003
        q = np.array(r[7:11], float)
        assert abs(np.linalg.norm(q) - 1) < 1e-6
    folder = tmp_path / "frames"
    folder.mkdir()
    cap = cv2.VideoCapture(str(video))
    for k in range(3):
        ok, img = cap.read()
        assert ok
        cv2.imwrite(str(folder / f"f{k:03d}.png"), img)
    cap.release()
    out2 = tmp_path / "det2.csv"
    assert (
        run_app(
            [
                "detect",
                str(folder),
                "--intrinsics",
                "600,600,319.5,239.5",
                "--tag-size",
                "0.04",
                "--tag-id",
                "0",
                "--out",
                str(out2),
            ]
        )
        == 0
    )
    assert len(out2.read_text().splitlines()) == 4


def test_detect_cli_bad_options_exit_2(video, capsys):
    assert run_app(["detect", str(video), "--intrinsics", "600,600"]) == 2
    assert "--intrinsics" in capsys.readouterr().err
    assert run_app(["detect", str(video), "--detector", "magic"]) == 2
    assert "unknown detector" in capsys.readouterr().err


def test_v4l_kind_is_registered_and_help_does_not_load_cv2():
    from cdprctl import adapter

    assert adapter.spec("v4l").config.endswith("V4LConfig")
    assert adapter.config_model("v4l").model_validate({"kind": "v4l", "device": "/dev/video2"}).device == "/dev/video2"
    code = (
        "import sys; from cdprctl.cli.app import run_app; rc = run_app(['--help']); "
        "assert 'cv2' not in sys.modules, 'cv2 imported'; sys.exit(rc)"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert "detect" in res.stdout and "calibrate" in res.stdout


def test_run_render_flag_needs_a_sim_backend_and_sets_render(tmp_path, capsys):
    assert run_app(["run", "--render", "--adapter", "v4l", "--out", str(tmp_path / "x")]) == 2
    assert "--render" in capsys.readouterr().err
    from cdprctl.cli.vision import apply_render
    from cdprctl.settings import config

    cfg = apply_render(config.build(), True)
    assert cfg.robot.adapters["sim"].render.enabled is True


@pytest.mark.slow
def test_detection_and_jpeg_encoding_run_off_the_loop_thread(video, robot, monkeypatch):
    """measure() only takes the detector thread's latest result: a detector that hangs never holds it up."""
    import threading

    from cdprctl.runlog import imagelog

    caller = threading.get_ident()
    detected_on, encoded_on = set(), set()
    real_encode = imagelog.encode_jpeg

    def encode(image, quality=80):
        encoded_on.add(threading.get_ident())
        return real_encode(image, quality)

    monkeypatch.setattr(imagelog, "encode_jpeg", encode)
    cfg = V4LConfig(device=str(video), fps=20.0, detector="aruco-subpix", image_log_rate_hz=1000.0)
    cam = v4l.V4LCamera(cfg, robot.camera.intrinsics, robot.tag)
    real_observe = cam.measurer._observe
    hang = threading.Event()

    def observe(image, t):
        detected_on.add(threading.get_ident())
        if hang.is_set():
            threading.Event().wait(2.0)  # a detector stuck on a frame
        return real_observe(image, t)

    cam.measurer._observe = observe
    log = FakeLog()
    cam.attach_log(log)
    try:
        m = None
        deadline = time.monotonic() + 5
        while m is None and time.monotonic() < deadline:
            m = cam.measure()
            time.sleep(0.01)
        assert m is not None
        hang.set()
        time.sleep(0.2)  # the detector is now inside a 2 s detection
        t0 = time.perf_counter()
        for _ in range(20):
            cam.measure()
        assert time.perf_counter() - t0 < 1.0  # twenty calls while the detector is stuck: none waited for it
    finally:
        cam.close()
    assert detected_on and caller not in detected_on
    assert encoded_on and caller not in encoded_on
    assert any(topic == "/camera/image" for topic, _, _ in log.messages)  # written by the caller, as encoded
