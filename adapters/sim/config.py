"""Configuration of the simulated robot (an ``adapters.sim`` section of a robot profile)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, SerializerFunctionWrapHandler, model_serializer, model_validator

NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]


class NoiseConfig(BaseModel):
    """Gaussian measurement noise of the simulated tag detector, 1σ, independent per frame."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    center_px: NonNegative = Field(default=0.1, description="tag centre, per image axis")
    translation_rel: NonNegative = Field(
        default=0.001, description="tag position, per axis, as a fraction of its depth"
    )
    rotation_deg: NonNegative = Field(default=0.03, description="tag orientation, per axis")


class TagLoss(BaseModel):
    """The tag is not detected from ``start_s`` for ``duration_s``."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    kind: Literal["tag_loss"] = "tag_loss"
    start_s: NonNegative
    duration_s: NonNegative


class Outlier(BaseModel):
    """One wrong detection at ``at_s``: the tag position is off by ``translation_m`` along x of the camera."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    kind: Literal["outlier"] = "outlier"
    at_s: NonNegative
    translation_m: float = 0.2


class FrozenCamera(BaseModel):
    """From ``start_s`` on the camera returns its last detection again and again (a stalled driver)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    kind: Literal["frozen_camera"] = "frozen_camera"
    start_s: NonNegative


class ReversedWinches(BaseModel):
    """From ``start_s`` on the winches turn the wrong way (a sign error in the drives)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    kind: Literal["reversed_winches"] = "reversed_winches"
    start_s: NonNegative


class WinchStuck(BaseModel):
    """From ``start_s`` on, the winch of cable ``cable`` (1-based) stands still: it pays cable neither in nor out."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    kind: Literal["winch_stuck"] = "winch_stuck"
    cable: Annotated[int, Field(ge=1, description="the cable, 1..m in the robot's cable order")]
    start_s: NonNegative


class Push(BaseModel):
    """At ``at_s`` the platform is struck: its momentum jumps by ``impulse_n_s`` (N·s, base frame, through the
    centre of mass) and its angular momentum by ``angular_impulse_n_m_s`` (N·m·s, base frame). Only the dynamic
    plant has momentum to change."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    kind: Literal["push"] = "push"
    at_s: NonNegative
    impulse_n_s: Annotated[list[Annotated[float, Field(ge=-100, le=100)]], Field(min_length=3, max_length=3)]
    angular_impulse_n_m_s: Annotated[
        list[Annotated[float, Field(ge=-10, le=10)]], Field(min_length=3, max_length=3)
    ] = Field(default_factory=lambda: [0.0, 0.0, 0.0])


Fault = Annotated[TagLoss | Outlier | FrozenCamera | ReversedWinches | WinchStuck | Push, Field(discriminator="kind")]


class RenderConfig(BaseModel):
    """Rendered-image simulation: the camera renders the tag from the true pose and the real detector measures it."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    enabled: bool = Field(
        default=False, description="render images and run the detector instead of the noisy ideal measurement"
    )
    detector: Literal["aruco-none", "aruco-subpix", "aruco-contour", "aruco-apriltag", "pupil"] = Field(
        default="pupil", description="tag detector (cdprctl.perception.vision.DETECTORS)"
    )
    blur_px: NonNegative = Field(default=0.5, description="Gaussian blur of the rendered image, sigma in px")
    noise: NonNegative = Field(default=2.0, description="Gaussian image noise, sigma in grey levels (0-255)")
    supersample: Annotated[int, Field(ge=1, le=8)] = Field(default=3, description="sub-pixels per pixel and axis")
    image_log_rate_hz: NonNegative = Field(default=2.0, description="rate of /camera/image in the log; 0: none")


#: fields added after runs were published, left out of a resolved config while they are off: the
#: config.yaml (and the log that embeds it) of every run that does not use them stays byte for byte the same
OMITTED_WHEN_OFF: dict[str, object] = {
    "latency_s": 0.0,
    "encoders": {"reads": "paid_out", "offset_m": 0.0, "noise_m": 0.0},
    "truth": None,
    "plant": "kinematic",
    "command_latency_periods": 0,
}

#: how the simulated platform moves (``plant`` of a sim or hil section): by the least-squares twist of the
#: cable velocities (rigid cables), or to the static equilibrium of elastic cables on their paid-out lengths
PlantKind = Literal["kinematic", "elastic", "dynamic"]


class EncoderConfig(BaseModel):
    """What the simulated winches' encoders report: the cable paid out by each drum, plus an offset and noise."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    reads: Literal["paid_out", "geometric"] = Field(
        default="paid_out",
        description=(
            "paid_out: the cable each drum has paid out (the integral of the winch velocities); geometric: the "
            "distance from exit to anchor point at the true pose, what a taut cable's encoder reads on a real "
            "robot. The kinematic plant moves the platform by the least-squares twist of the eight cable velocities, "
            "so a command outside the range of the true cable Jacobian makes the two drift apart (by about 1 mm "
            "in a 6 s run); identification needs geometric"
        ),
    )
    offset_m: float | list[float] = Field(
        default=0.0,
        description=("added to every reading: one value for all cables or one per cable (a length calibration error)"),
    )
    noise_m: NonNegative = Field(default=0.0, description="Gaussian noise of each reading, 1 sigma")


class SimConfig(BaseModel):
    """The simulated robot: a plant (kinematic or elastic) that holds the truth (README, "The simulated robot")."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    kind: Literal["sim"] = "sim"
    plant: PlantKind = Field(
        default="kinematic",
        description=(
            "kinematic: the platform moves by the least-squares twist of the cable velocities, as if the cables "
            "were rigid rods (the paper's reproduction); elastic: each cable is a one-sided spring of stiffness "
            "cables.axial_stiffness_n / L on its paid-out length L, and the platform hangs at the static "
            "equilibrium of gravity and the taut cables, solved at every plant step (cables go slack); dynamic: the "
            "platform is a rigid body on those elastic cables, integrated by MuJoCo at 1 kHz (it swings; the extra "
            "[mujoco])"
        ),
    )
    truth: str | None = Field(
        default=None,
        description=(
            "the robot profile (shipped name or path) the simulated robot is built from: its geometry, cables, camera "
            "and tag are the truth, while the controller's model comes from the profile holding this section; "
            "none: the same profile is both"
        ),
    )
    noise: NoiseConfig = Field(default_factory=NoiseConfig)
    lag: bool = Field(default=True, description="winches follow commands through the robot's first-order lag")
    substeps: Annotated[int, Field(ge=1, le=100)] = Field(
        default=1, description="plant integration steps per control period"
    )
    latency_s: NonNegative = Field(
        default=0.0,
        description=(
            "camera latency: the frame delivered at t is the one exposed at t - latency_s, with that time stamp"
        ),
    )
    command_latency_periods: Annotated[int, Field(ge=0, le=1)] = Field(
        default=0,
        description=(
            "0: a command acts at once; 1: it acts from the next period's start, as on the CAN robot "
            "(latched and sent with the period's SYNC)"
        ),
    )
    encoders: EncoderConfig = Field(default_factory=EncoderConfig, description="the winches' length readings")
    render: RenderConfig = Field(default_factory=RenderConfig, description="rendered-image simulation (off by default)")
    faults: list[Fault] = Field(default_factory=list, description="faults to inject, for testing the safety logic")

    @model_validator(mode="after")
    def _push_needs_momentum(self) -> SimConfig:
        for j, fault in enumerate(self.faults):
            if isinstance(fault, Push) and self.plant != "dynamic":
                raise ValueError(f"faults[{j}] (push) needs plant: dynamic; the {self.plant} plant has no momentum")
        return self

    @model_serializer(mode="wrap")
    def _omit_off(self, handler: SerializerFunctionWrapHandler) -> dict[str, object]:
        data = handler(self)
        for name, off in OMITTED_WHEN_OFF.items():
            if name in data and data[name] == off:
                del data[name]
        return data
