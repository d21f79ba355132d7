"""``cdprctl examples``: the video, frames and boards it writes are what detect and calibrate measure correctly."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import yaml

pytestmark = pytest.mark.slow


def test_examples_detect_and_calibrate_find_the_truth(cli, tmp_path):
    out = tmp_path / "ex"
    code, printed, err = cli("examples", "--out", out)
    assert code == 0, err
    assert "cdprctl calibrate" in printed and "cdprctl detect" in printed
    truth = {int(r["frame"]): r for r in csv.DictReader((out / "tag_truth.csv").open())}
    assert len(truth) == 40 and len(list((out / "frames").glob("*.png"))) == 5

    code, _, err = cli("detect", out / "tag.avi", "--out", tmp_path / "tags.csv")
    assert code == 0, err
    rows = list(csv.DictReader((tmp_path / "tags.csv").open()))
    assert len(rows) == 40  # the tag in every frame
    for r in rows:
        t = truth[int(r["frame"])]
        err_m = np.linalg.norm([float(r[c]) - float(t[c]) for c in ("x", "y", "z")])
        assert err_m < 2e-3, (r["frame"], err_m)  # the detector's accuracy at 0.12–0.35 m (docs/vision.md)

    code, _, err = cli("calibrate", out / "board", "--board", "chessboard:9x6:0.025", "--out", tmp_path / "cam.yaml")
    assert code == 0, err
    want = yaml.safe_load((out / "board_truth.yaml").read_text())
    got = yaml.safe_load((tmp_path / "cam.yaml").read_text())["camera"]["intrinsics"]
    for key in ("fx", "fy", "cx", "cy"):
        assert got[key] == pytest.approx(want[key], abs=1.0), key
    assert got["distortion"][0] == pytest.approx(want["distortion"][0], abs=0.03)  # k1 (k2, k3 trade off)

    assert cli("examples", "--out", out)[0] == 2  # not empty: --force to write into it
