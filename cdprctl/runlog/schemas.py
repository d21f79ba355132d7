"""JSON Schemas of the run log's topics (``schema encoding="jsonschema"``).

Foxglove schemas are copied as Foxglove publishes them (the parts cdprctl
writes); ``cdprctl.*`` schemas describe the topics listed in the README.
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "COMPRESSED_IMAGE_SCHEMA",
    "CONTROL_SCHEMA",
    "ESTIMATE_SCHEMA",
    "FRAME_TRANSFORMS_SCHEMA",
    "IMAGE_ANNOTATIONS_SCHEMA",
    "LOG_LEVELS",
    "LOG_SCHEMA",
    "SCENE_UPDATE_SCHEMA",
    "TAG_SCHEMA",
    "TRUTH_SCHEMA",
    "TRUTH_TENSIONS_SCHEMA",
    "WINCHES_SCHEMA",
    "WINCHES_TENSIONS_SCHEMA",
]

#: ``foxglove.LogLevel`` values by level name.
LOG_LEVELS: dict[str, int] = {"DEBUG": 1, "INFO": 2, "WARNING": 3, "ERROR": 4, "FATAL": 5}

_TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}

_VECTOR3 = {
    "title": "foxglove.Vector3",
    "type": "object",
    "properties": {
        "x": {"type": "number", "description": "x coordinate length"},
        "y": {"type": "number", "description": "y coordinate length"},
        "z": {"type": "number", "description": "z coordinate length"},
    },
    "required": ["x", "y", "z"],
}

_QUATERNION = {
    "title": "foxglove.Quaternion",
    "type": "object",
    "properties": {
        "x": {"type": "number", "description": "x value"},
        "y": {"type": "number", "description": "y value"},
        "z": {"type": "number", "description": "z value"},
        "w": {"type": "number", "description": "w value"},
    },
    "required": ["x", "y", "z", "w"],
}

_POSE = {
    "title": "foxglove.Pose",
    "description": "Platform pose in the base frame (bTp): position in metres, "
    "orientation as a unit quaternion (x, y, z, w), w >= 0",
    "type": "object",
    "properties": {
        "position": {**_VECTOR3, "description": "Platform origin in the base frame (m)"},
        "orientation": {**_QUATERNION, "description": "Platform orientation in the base frame"},
    },
    "required": ["position", "orientation"],
}

_T = {"type": "number", "description": "Seconds since the run start"}


def _numbers(description: str, n: int | None = None) -> dict[str, Any]:
    """JSON Schema of an array of numbers, of length ``n`` if given."""
    s: dict[str, Any] = {"type": "array", "items": {"type": "number"}, "description": description}
    if n is not None:
        s["minItems"] = n
        s["maxItems"] = n
    return s


#: JSON Schema of ``/cdpr/control`` (``cdprctl.Control``).
CONTROL_SCHEMA: dict[str, Any] = {
    "title": "cdprctl.Control",
    "description": "One iteration of the 2.5D visual servoing control law",
    "type": "object",
    "properties": {
        "t": _T,
        "s": _numbers("Current visual feature vector", 6),
        "s_star": _numbers("Desired visual feature vector", 6),
        "error": _numbers("Feature error s - s*", 6),
        "gain": {"type": "number", "description": "Control gain lambda"},
        "camera_velocity_cmd": _numbers("Commanded camera twist (v m/s, omega rad/s)", 6),
        "cable_velocity_cmd": _numbers("Commanded cable velocities, one per cable (m/s)"),
        "tag_center_px": _numbers("Measured tag centre in the image (u, v) px", 2),
        "clipped": {
            "type": "boolean",
            "description": "True when the cable velocities were scaled down to the speed limit",
        },
        "holding": {
            "type": "boolean",
            "description": "True when no valid measurement came: zero velocity sent, last features repeated",
        },
    },
    "required": [
        "t",
        "s",
        "s_star",
        "error",
        "gain",
        "camera_velocity_cmd",
        "cable_velocity_cmd",
        "tag_center_px",
    ],
}

#: JSON Schema of ``/sim/truth`` (``cdprctl.Truth``).
TRUTH_SCHEMA: dict[str, Any] = {
    "title": "cdprctl.Truth",
    "description": "Ground truth of the simulated plant at one iteration",
    "type": "object",
    "properties": {
        "t": _T,
        "platform_pose": _POSE,
        "camera_position_base": _numbers("Camera origin in the base frame (m)", 3),
        "tag_center_px": _numbers("True tag centre in the image (u, v) px", 2),
        "cable_lengths": _numbers("Cable lengths, one per cable (m)"),
    },
    "required": ["t", "platform_pose", "camera_position_base", "tag_center_px", "cable_lengths"],
}

#: ``/sim/truth`` of an elastic plant: the cables' tensions and free lengths as well.
TRUTH_TENSIONS_SCHEMA: dict[str, Any] = {
    **TRUTH_SCHEMA,
    "properties": {
        **TRUTH_SCHEMA["properties"],
        "tensions": _numbers("Cable tensions, one per cable (N)"),
        "free_lengths": _numbers("Free (paid-out, unstretched) cable lengths, one per cable (m)"),
        "twist": _numbers("The dynamic plant: the platform's body twist (v m/s, ω rad/s), both in F_p"),
    },
    "required": [*TRUTH_SCHEMA["required"], "tensions", "free_lengths"],
}

#: JSON Schema of ``/cdpr/estimate`` (``cdprctl.Estimate``).
ESTIMATE_SCHEMA: dict[str, Any] = {
    "title": "cdprctl.Estimate",
    "description": "Platform pose as estimated by the controller (eq. 33)",
    "type": "object",
    "properties": {"t": _T, "platform_pose": _POSE},
    "required": ["t", "platform_pose"],
}

#: JSON Schema of ``/cdpr/winches`` (``cdprctl.Winches``).
WINCHES_SCHEMA: dict[str, Any] = {
    "title": "cdprctl.Winches",
    "description": "Cable lengths and velocities as the winches report them (encoders), once per iteration",
    "type": "object",
    "properties": {
        "t": _T,
        "stamp": {"type": "number", "description": "Time of the reading on the run's clock (s)"},
        "lengths": _numbers("Cable lengths the encoders report, one per cable (m)"),
        "velocities": _numbers("Cable velocities the drives report, one per cable (m/s)"),
    },
    "required": ["t", "stamp", "lengths", "velocities"],
}

#: ``/cdpr/winches`` of a run that knows tensions: the winches' own, in the readings where they report them.
WINCHES_TENSIONS_SCHEMA: dict[str, Any] = {
    **WINCHES_SCHEMA,
    "properties": {
        **WINCHES_SCHEMA["properties"],
        "tensions": _numbers("Cable tensions the winches report, one per cable (N); absent: unknown"),
    },
}

#: JSON Schema of ``/camera/tag`` (``cdprctl.TagMeasurement``).
TAG_SCHEMA: dict[str, Any] = {
    "title": "cdprctl.TagMeasurement",
    "description": "One tag measurement as the camera delivered it, before any check of the run loop",
    "type": "object",
    "properties": {
        "t": _T,
        "stamp": {"type": "number", "description": "Exposure time of the frame on the run's clock (s)"},
        "tag_id": {"type": "integer", "description": "Id of the tag measured"},
        "tag_pose_camera": {
            **_POSE,
            "description": "cTo: the tag pose in the camera frame (position m, orientation x, y, z, w)",
        },
        "center_xy": _numbers("Tag centre, normalized image coordinates (X/Z, Y/Z)", 2),
        "center_px": _numbers("Tag centre, ideal pinhole pixel (u, v)", 2),
    },
    "required": ["t", "stamp", "tag_id", "tag_pose_camera", "center_xy", "center_px"],
}

#: JSON Schema of ``foxglove.FrameTransforms`` (as published by Foxglove).
FRAME_TRANSFORMS_SCHEMA: dict[str, Any] = {
    "title": "foxglove.FrameTransforms",
    "description": "An array of FrameTransform messages",
    "type": "object",
    "properties": {
        "transforms": {
            "type": "array",
            "items": {
                "title": "foxglove.FrameTransform",
                "description": "A transform between two reference frames in 3D space",
                "type": "object",
                "properties": {
                    "timestamp": {**_TIME, "description": "Timestamp of transform"},
                    "parent_frame_id": {"type": "string", "description": "Name of the parent frame"},
                    "child_frame_id": {"type": "string", "description": "Name of the child frame"},
                    "translation": {
                        **_VECTOR3,
                        "description": "Translation component of the transform",
                    },
                    "rotation": {**_QUATERNION, "description": "Rotation component of the transform"},
                },
                "required": [
                    "timestamp",
                    "parent_frame_id",
                    "child_frame_id",
                    "translation",
                    "rotation",
                ],
            },
            "description": "Array of transforms",
        }
    },
    "required": ["transforms"],
}

#: JSON Schema of ``foxglove.Log`` (as published by Foxglove).
LOG_SCHEMA: dict[str, Any] = {
    "title": "foxglove.Log",
    "description": "A log message",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "Timestamp of log message"},
        "level": {
            "title": "foxglove.LogLevel",
            "description": "Log level",
            "oneOf": [
                {"title": "UNKNOWN", "const": 0},
                {"title": "DEBUG", "const": 1},
                {"title": "INFO", "const": 2},
                {"title": "WARNING", "const": 3},
                {"title": "ERROR", "const": 4},
                {"title": "FATAL", "const": 5},
            ],
        },
        "message": {"type": "string", "description": "Log message"},
        "name": {"type": "string", "description": "Process or node name"},
        "file": {"type": "string", "description": "Filename"},
        "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
    },
    "required": ["timestamp", "level", "message", "name", "file", "line"],
}


# ---------------------------------------------------------------- camera topics

_IMG_TIME = {
    "type": "object",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}
_COLOR = {"type": "object", "properties": {k: {"type": "number"} for k in "rgba"}}
_POINT2 = {"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}}}

#: JSON Schema of ``foxglove.CompressedImage`` (``data`` base64 in JSON encoding).
COMPRESSED_IMAGE_SCHEMA: dict[str, Any] = {
    "title": "foxglove.CompressedImage",
    "description": "A compressed image",
    "type": "object",
    "properties": {
        "timestamp": _IMG_TIME,
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"},
    },
}

#: JSON Schema of ``foxglove.ImageAnnotations`` (the parts written here: points and texts).
IMAGE_ANNOTATIONS_SCHEMA: dict[str, Any] = {
    "title": "foxglove.ImageAnnotations",
    "description": "Array of annotations for a 2D image",
    "type": "object",
    "properties": {
        "circles": {"type": "array", "items": {"type": "object"}},
        "points": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "timestamp": _IMG_TIME,
                    "type": {"type": "integer"},
                    "points": {"type": "array", "items": _POINT2},
                    "outline_color": _COLOR,
                    "outline_colors": {"type": "array", "items": _COLOR},
                    "fill_color": _COLOR,
                    "thickness": {"type": "number"},
                },
            },
        },
        "texts": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "timestamp": _IMG_TIME,
                    "position": _POINT2,
                    "text": {"type": "string"},
                    "font_size": {"type": "number"},
                    "text_color": _COLOR,
                    "background_color": _COLOR,
                },
            },
        },
    },
}


_RGBA: dict[str, Any] = {
    "title": "foxglove.Color",
    "type": "object",
    "properties": {c: {"type": "number", "minimum": 0, "maximum": 1} for c in "rgba"},
    "required": ["r", "g", "b", "a"],
}

#: JSON Schema of ``/scene`` (``foxglove.SceneUpdate``, the fields cdprctl writes: boxes and lines).
SCENE_UPDATE_SCHEMA: dict[str, Any] = {
    "title": "foxglove.SceneUpdate",
    "description": "An update to the entities displayed in a 3D scene",
    "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": {"type": "object"}},
        "entities": {
            "type": "array",
            "items": {
                "title": "foxglove.SceneEntity",
                "type": "object",
                "properties": {
                    "timestamp": _TIME,
                    "frame_id": {"type": "string"},
                    "id": {"type": "string"},
                    "lifetime": _TIME,
                    "frame_locked": {"type": "boolean"},
                    "metadata": {"type": "array", "items": {"type": "object"}},
                    "arrows": {"type": "array", "items": {"type": "object"}},
                    "cubes": {
                        "type": "array",
                        "items": {
                            "title": "foxglove.CubePrimitive",
                            "type": "object",
                            "properties": {"pose": _POSE, "size": _VECTOR3, "color": _RGBA},
                        },
                    },
                    "spheres": {"type": "array", "items": {"type": "object"}},
                    "cylinders": {"type": "array", "items": {"type": "object"}},
                    "lines": {
                        "type": "array",
                        "items": {
                            "title": "foxglove.LinePrimitive",
                            "type": "object",
                            "properties": {
                                "type": {"type": "integer", "description": "0 line strip, 1 line loop, 2 line list"},
                                "pose": _POSE,
                                "thickness": {"type": "number"},
                                "scale_invariant": {"type": "boolean"},
                                "points": {"type": "array", "items": _VECTOR3},
                                "color": _RGBA,
                                "colors": {"type": "array", "items": _RGBA},
                                "indices": {"type": "array", "items": {"type": "integer", "minimum": 0}},
                            },
                        },
                    },
                    "triangles": {"type": "array", "items": {"type": "object"}},
                    "texts": {"type": "array", "items": {"type": "object"}},
                    "models": {"type": "array", "items": {"type": "object"}},
                },
            },
        },
    },
}
