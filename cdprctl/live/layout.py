"""The Foxglove layout shipped as ``docs/foxglove-layout.json``, built with the SDK's types (``foxglove.layouts``).

Left: the camera image with the tag annotations over it, and the 3D view of
the frames (``base``, ``platform`` = truth where the backend has it,
``platform_estimate``, the cameras and the tag). Right: the feature error
and the commanded cable velocities of ``/cdpr/control``, the stop button
(the stop service) and ``/log``. It serves a live view and a log file alike.

Regenerate the file with ``python -m cdprctl.live.layout > docs/foxglove-layout.json``
(a test checks that it is current).
"""

from __future__ import annotations

import json
from typing import Any

from .server import STOP_SERVICE, require_sdk

__all__ = ["ERROR_LABELS", "layout", "layout_json"]

#: The six entries of ``error`` = s − s*, s = (X, Y, Z of c*t_c; x, y of the tag centre; θu_z) (docs/conventions.md).
ERROR_LABELS = ("e X (m)", "e Y (m)", "e Z (m)", "e x", "e y", "e θu_z (rad)")


def layout(n_cables: int = 8) -> Any:
    """The layout as a ``foxglove.layouts.Layout`` (``n_cables`` series in the cable-velocity plot)."""
    require_sdk()
    import foxglove.layouts as fl

    def plot(title: str, paths: list[tuple[str, str]]) -> Any:
        return fl.PlotPanel(
            title=title,
            config=fl.PlotConfig(
                paths=[fl.PlotSeries(value=v, label=label, timestamp_method="receiveTime") for v, label in paths],
                show_legend=True,
                legend_display="left",
                x_axis_val="timestamp",
            ),
        )

    image = fl.ImagePanel(
        title="camera and tag",
        config=fl.ImageConfig(
            image_mode=fl.ImageModeConfig(
                image_topic="/camera/image",
                annotations={"/camera/annotations": fl.ImageAnnotationSettings(visible=True)},
            )
        ),
    )
    frames = ["base", "platform", "platform_estimate", "camera", "camera_estimate", "tag"]
    scene = fl.ThreeDeePanel(
        title="platform (truth) and estimate",
        config=fl.ThreeDeeConfig(
            follow_tf="base",
            scene=fl.BaseRendererSceneSettings(transforms=fl.BaseRendererTransforms(show_label=True, axis_size=0.15)),
            transforms={f"frame:{f}": fl.BaseRendererLayerSettingsTransform(visible=True) for f in frames},
        ),
    )
    errors = plot("feature error s − s*", [(f"/cdpr/control.error[{i}]", ERROR_LABELS[i]) for i in range(6)])
    cables = plot(
        "commanded cable velocities (m/s)",
        [(f"/cdpr/control.cable_velocity_cmd[{i}]", f"cable {i + 1}") for i in range(n_cables)],
    )
    stop = fl.ServiceCallPanel(
        title="stop the run",
        config=fl.ServiceCallConfig(
            service_name=STOP_SERVICE,
            request_payload="{}",
            layout="vertical",
            button_text="STOP (as Ctrl-C)",
            button_tooltip="safe stop: zero cable velocity, drives disabled, log finalised, exit 130",
            button_color="#d32f2f",
        ),
    )
    log = fl.LogPanel(title="/log", config=fl.LogConfig(topic_to_render="/log"))

    def split(direction: str, *items: tuple[float, Any]) -> Any:
        return fl.SplitContainer(
            direction=direction,  # type: ignore[arg-type]
            items=[fl.SplitItem(proportion=p, content=c) for p, c in items],
        )

    return fl.Layout(
        content=split(
            "row",
            (1.0, split("column", (1.0, image), (1.0, scene))),
            (1.0, split("column", (1.0, errors), (1.0, cables), (0.8, split("row", (1.0, stop), (2.0, log))))),
        )
    )


def layout_json(n_cables: int = 8) -> str:
    """The layout as indented JSON text (what ``docs/foxglove-layout.json`` holds)."""
    return json.dumps(json.loads(layout(n_cables).to_json()), indent=2, ensure_ascii=False) + "\n"


if __name__ == "__main__":  # pragma: no cover - regenerates the docs file
    print(layout_json(), end="")
