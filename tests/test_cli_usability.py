"""What a new user meets first: detect's checks of its source, --adapter names, help texts."""

from __future__ import annotations

import os

import cv2
import pytest
from videos import write_tag_video

from cdprctl.perception import render
from cdprctl_adapters.v4l import camera as v4l


@pytest.fixture(scope="module")
def tag_video(tmp_path_factory):
    """A 640×480 MJPG video at 20 fps of the tag 0.25 m away."""
    poses = (render.look_at_pose(0.25, tilt_deg=10 + k) for k in range(3))
    return write_tag_video(tmp_path_factory.mktemp("video") / "tag.avi", poses)


@pytest.fixture(scope="module")
def tag_folder(tmp_path_factory):
    """Two 640×480 PNG frames of the tag."""
    folder = tmp_path_factory.mktemp("frames")
    r = render.TagRenderer(fx=600, fy=600, cx=319.5, cy=239.5, width=640, height=480, tag_id=0, size_m=0.04)
    for k in range(2):
        cv2.imwrite(str(folder / f"f{k}.png"), r.render(render.look_at_pose(0.25, tilt_deg=10 + k)).image)
    return folder


# ------------------------------------------------------------------ detect


def test_detect_checks_size_on_every_image_of_a_folder(cli, tag_folder, tmp_path):
    out = tmp_path / "t.csv"
    code, _, err = cli("detect", tag_folder, "--size", "1280x720", "--detector", "aruco-subpix", "--out", out)
    assert code == 2 and "f0.png" in err and "640x480, not the 1280x720 of --size" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
    code, _, err = cli("detect", tag_folder, "--size", "640x480", "--detector", "aruco-subpix", "--out", out)
    assert code == 0, err
    assert len(out.read_text().splitlines()) == 3


def test_detect_refuses_fourcc_on_an_image_folder(cli, tag_folder):
    code, _, err = cli("detect", tag_folder, "--fourcc", "MJPG")
    assert code == 2 and "--fourcc" in err and "image folder" in err


@pytest.mark.parametrize(
    "option,value,needle",
    [
        ("--fps", "30", "20 fps, not the 30 of --fps"),
        ("--fourcc", "YUYV", "codec is 'MJPG', not the 'YUYV' of --fourcc"),
    ],
)
def test_detect_reports_fps_and_fourcc_a_video_file_does_not_have(cli, tag_video, tmp_path, option, value, needle):
    out = tmp_path / "t.csv"
    code, _, err = cli("detect", tag_video, option, value, "--detector", "aruco-subpix", "--out", out)
    assert code == 2 and needle in err and str(tag_video) in err, err
    assert not out.exists()


def test_detect_accepts_what_a_video_file_has(cli, tag_video, tmp_path):
    out = tmp_path / "t.csv"
    code, _, err = cli(
        "detect",
        tag_video,
        "--fps",
        "20",
        "--fourcc",
        "mjpg",
        "--size",
        "640x480",
        "--detector",
        "aruco-subpix",
        "--out",
        out,
    )
    assert code == 0, err
    assert len(out.read_text().splitlines()) == 4


@pytest.mark.skipif(os.path.exists("/dev/video7"), reason="this machine has a /dev/video7")
def test_detect_camera_index_without_a_camera_says_so(cli):
    code, _, err = cli("detect", "7", "--frames", "1")
    assert code == 2
    assert "7 (/dev/video7) does not exist" in err and "busy" not in err


class _Unopened:
    def isOpened(self):
        return False

    def release(self):
        pass


def test_detect_device_that_exists_but_does_not_open(cli, monkeypatch):
    monkeypatch.setattr(v4l, "capture_factory", lambda *a: _Unopened())
    monkeypatch.setattr(v4l.os.path, "exists", lambda p: True)
    monkeypatch.setattr(v4l.os, "access", lambda p, mode: True)
    code, _, err = cli("detect", "/dev/video0")
    assert code == 2 and "in use by another program" in err
    monkeypatch.setattr(v4l.os, "access", lambda p, mode: False)
    code, _, err = cli("detect", "/dev/video0")
    assert code == 2 and "no read/write permission on /dev/video0" in err


# ------------------------------------------------------------------ --adapter


@pytest.mark.parametrize("command", [("run",), ("hw", "check")])
def test_a_listed_backend_kind_without_a_profile_section_is_a_one_line_error(cli, tmp_path, command):
    out = tmp_path / "run"
    extra = ("--out", out) if command == ("run",) else ()
    code, _, err = cli(*command, "--adapter", "canopen", *extra)
    assert code == 2, err
    assert err.startswith("cdprctl: error: --adapter:") and len(err.strip().splitlines()) == 1
    assert "no section in the robot profile" in err and "use --adapter acrobot (kind canopen)" in err
    assert "internal error" not in err and not out.exists()


# ------------------------------------------------------------------ help texts


def _command_paths():
    """Every command and group of the CLI, as argument lists (the root is [])."""
    import typer.main

    from cdprctl.cli.app import app

    def walk(cmd, path):
        yield path
        for name, sub in getattr(cmd, "commands", {}).items():
            yield from walk(sub, [*path, name])

    return list(walk(typer.main.get_command(app), []))


COMMANDS = _command_paths()


def test_the_walk_finds_every_command():
    names = {" ".join(p) for p in COMMANDS}
    assert {"run", "sweep", "detect", "calibrate", "profiles schema", "workspace map", "hw check", "recover"} <= names


@pytest.mark.parametrize("path", COMMANDS, ids=lambda p: " ".join(p) or "cdprctl")
def test_help_is_clean_and_minus_h_works(cli, path):
    import re

    code, long_help, err = cli(*path, "--help")
    assert code == 0, err
    code, short_help, err = cli(*path, "-h")
    assert code == 0, err
    assert short_help == long_help
    assert "-h, --help" in long_help
    # no Python annotations shown to the user
    assert not re.search(r"<(str|int|float|path|list\[[^>]*\])>", long_help), long_help
    # no default stated twice: an option's help says "Default: ..." or typer adds "[default: ...]", not both
    for block in re.split(r"\n(?=  -)", long_help):
        flat = " ".join(block.split())
        assert len(re.findall(r"\bdefault\b", flat, flags=re.IGNORECASE)) <= 1, flat


def test_profiles_schema_help_lists_every_kind(cli):
    _, out, _ = cli("profiles", "schema", "--help")
    flat = " ".join(out.split())
    for kind in ("robot", "task", "perturbation", "bounds", "run"):
        assert kind in flat.split("Arguments:")[1].split("Options:")[0]


def test_help_says_what_happens(cli):
    """Help texts name what the commands do: the shipped perturbations, the hw default, set-lengths' JSON."""
    from cdprctl.settings.profiles import shipped_names

    flat = lambda *path: " ".join(cli(*path, "--help")[1].split())  # noqa: E731
    run_help = flat("run")
    for name in shipped_names("perturbation"):
        assert f"|{name}|" in run_help or f"{name}|" in run_help, name
    set_lengths = flat("hw", "set-lengths")
    assert "metrics.json" not in set_lengths and "new_offsets_m" in set_lengths
    assert "REAL robot" in set_lengths and "REAL robot" in flat("hw", "goto")
    assert "real robot" in flat("hw") and "defaults to sim" in flat("hw")
    assert "RANGE" not in flat("identify") and "--poses 2..200" in flat("identify")
    assert "worst perturbation" in flat("workspace", "check")
    code, out, err = cli("workspace", "check", "--pose", "0.107,-0.026,0.35,20,-20,0", "--bounds", "fig5b")
    assert code in (0, 1), err
    assert "worst perturbation" in out and "hand-eye" in out  # printed, not only in --json
