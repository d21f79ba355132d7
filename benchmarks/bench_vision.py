"""Speed and accuracy of each tag detector option, side by side.

    python benchmarks/bench_vision.py [--frames 60] [--markdown]

For each detector of cdprctl.perception.vision.DETECTORS, on the same rendered frames
(tag36h11, 4 cm, 600 px focal length at 640×480, scaled for 1280×720):

- ms per frame for detection + IPPE pose at 640×480 and 1280×720 (median
  of per-frame times), and the ratio to the fastest option;
- translation / rotation error against ground truth over the issue's range
  (0.09–0.6 m, tilts to 40°, blur σ 0–1.2 px, noise σ 0–4 grey levels);
- translation error p95 at 0.3 m, against the target (≤ 10 ms at 640×480 with
  p95 ≤ 2 mm at 0.3 m).

Other jobs on the machine inflate the times; accuracy is deterministic (seeded).
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import numpy as np

from cdprctl.perception import vision
from cdprctl.perception import vision_accuracy as va


def ms_per_frame(detector: str, frames: list[va.Frame], fx: float) -> float:
    h, w = frames[0].image.shape[:2]
    K = np.array([[fx, 0, (w - 1) / 2], [0, fx, (h - 1) / 2], [0, 0, 1.0]])
    est = vision.TagPoseEstimator(K, np.zeros(0), 0.04, 0, vision.TagDetector(detector))
    times = []
    for f in frames:
        t0 = time.perf_counter()
        est.observe(f.image)
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60, help="frames per scene")
    ap.add_argument("--markdown", action="store_true", help="print markdown tables (docs/vision.md)")
    a = ap.parse_args()
    dets = list(vision.DETECTORS)
    try:
        import pupil_apriltags  # noqa: F401
    except ImportError:
        dets.remove("pupil")
        print("pupil-apriltags not installed: 'pupil' skipped")
    full = va.scene(a.frames, seed=1)
    at03 = va.scene(a.frames, seed=2, distance_m=(0.3, 0.3))
    hd = va.scene(max(20, a.frames // 2), seed=3, width=1280, height=720, fx=900.0)
    rows = []
    for d in dets:
        s, s3 = va.evaluate(d, full).row(), va.evaluate(d, at03).row()
        rows.append((d, ms_per_frame(d, full, 600.0), ms_per_frame(d, hd, 900.0), s, s3))
    fast640 = min(r[1] for r in rows)
    fast720 = min(r[2] for r in rows)
    print(
        f"# {platform.processor() or platform.machine()}, python {platform.python_version()}, "
        f"{a.frames} frames per scene"
    )
    print("\n| detector | ms 640×480 | × fastest | ms 1280×720 | × fastest | target met (≤10 ms, p95 ≤2 mm @0.3 m) |")
    print("|---|---:|---:|---:|---:|:---:|")
    for d, m640, m720, _, s3 in rows:
        ok = m640 <= 10.0 and s3["t_p95_mm"] <= 2.0
        print(
            f"| {d} | {m640:.2f} | {m640 / fast640:.2f} | {m720:.2f} | {m720 / fast720:.2f} | {'yes' if ok else 'no'} |"
        )
    print("\nAccuracy, 0.09–0.6 m, tilt ≤ 40°, blur σ ≤ 1.2 px, noise σ ≤ 4 (translation mm, rotation deg):\n")
    print(
        "| detector | detected | t median | t p95 | t max | r median | r p95 | r max | corner err median px | t p95 @0.3 m |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for d, _, _, s, s3 in rows:
        print(
            f"| {d} | {100 * s['detected']:.0f} % | {s['t_med_mm']:.2f} | {s['t_p95_mm']:.2f} | {s['t_max_mm']:.2f} | "
            f"{s['r_med_deg']:.3f} | {s['r_p95_deg']:.3f} | {s['r_max_deg']:.2f} | {s['corner_med_px']:.3f} | "
            f"{s3['t_p95_mm']:.2f} |"
        )


if __name__ == "__main__":
    main()
