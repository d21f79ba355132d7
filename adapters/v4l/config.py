"""Configuration of the V4L camera backend (an ``adapters.v4l`` section of a robot profile)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]


class V4LConfig(BaseModel):
    """A camera opened by OpenCV: ``/dev/videoN``, ``/dev/v4l/by-id/…`` (V4L2), or a file path.

    ``fourcc``, ``width``, ``height`` and ``fps`` are requested from the
    driver and read back; a driver that ignores them is an error. None
    leaves the driver's choice. Files are played at ``fps`` (else the file's
    own rate) so that the newest-frame reader behaves as with a camera.
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    kind: Literal["v4l"] = "v4l"
    device: str = Field(
        default="/dev/video0", description="device node, by-id path, index, video file or image-sequence pattern"
    )
    fourcc: Annotated[str, Field(min_length=4, max_length=4)] | None = Field(default="MJPG", description="pixel format")
    width: Annotated[int, Field(gt=0)] | None = Field(
        default=None, description="frame width (px); default: the profile's intrinsics"
    )
    height: Annotated[int, Field(gt=0)] | None = Field(
        default=None, description="frame height (px); default: the profile's intrinsics"
    )
    fps: Positive | None = Field(default=30.0, description="frame rate requested from the driver")
    detector: Literal["aruco-none", "aruco-subpix", "aruco-contour", "aruco-apriltag", "pupil"] = Field(
        default="pupil", description="tag detector (cdprctl.perception.vision.DETECTORS)"
    )
    stale_after_s: Positive = Field(default=0.25, description="a newest frame older than this is stale: no measurement")
    first_frame_timeout_s: Positive = Field(default=3.0, description="how long to wait for the first frame")
    image_log_rate_hz: NonNegative = Field(default=2.0, description="rate of /camera/image in the log; 0: none")
    jpeg_quality: Annotated[int, Field(ge=1, le=100)] = 80

    @field_validator("fourcc")
    @classmethod
    def _printable(cls, v: str | None) -> str | None:
        if v is not None and not v.isprintable():
            raise ValueError("fourcc must be 4 printable characters, e.g. MJPG or YUYV")
        return v
