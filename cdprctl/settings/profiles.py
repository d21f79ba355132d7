"""Profiles: pydantic models of the robot, the task and the perturbation set, and their loading.

A profile is a YAML file, found by shipped name (``acrobot``, ``paper``,
``none``/``V1``/``V2``) or by path. Every failure to load becomes a
:class:`~cdprctl.errors.ProfileError` naming the file and the field.
Units are SI; fields ending in ``_deg`` are degrees; pose vectors are
``[x, y, z, rx_deg, ry_deg, rz_deg]`` with R = Rx·Ry·Rz (docs/conventions.md).
"""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_serializer,
    model_validator,
)
from pydantic_core import PydanticCustomError

from ..errors import ProfileError, format_loc, validation_error
from .registry import AdapterConfig, validate_sections
from .yamlio import read_yaml

MAX_ITERATIONS = 2e6  # a run longer than this is a typo in timeout_s or dt_s
N_CABLES = 8  # the static-feasibility test every run makes (cdprctl.workspace) is written for 8 cables
COINCIDENT_M = 1e-9  # exit points closer than this are one point

# Finite and within ±1e6: larger magnitudes are no physical quantity of a robot profile, and their squares
# and products would overflow or make the geometry singular to working precision.
FiniteFloat = Annotated[float, Field(allow_inf_nan=False, ge=-1e6, le=1e6)]
Vec2 = Annotated[list[FiniteFloat], Field(min_length=2, max_length=2)]
Vec3 = Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)]
Pose6 = Annotated[
    list[FiniteFloat], Field(min_length=6, max_length=6, description="[x, y, z] m, [rx, ry, rz] deg, R = Rx·Ry·Rz")
]
Positive = Annotated[float, Field(gt=0, le=1e6, allow_inf_nan=False)]
PositiveVec3 = Annotated[list[Positive], Field(min_length=3, max_length=3)]
NonNegative = Annotated[float, Field(ge=0, le=1e6, allow_inf_nan=False)]


class StrictModel(BaseModel):
    """Base of every profile model: unknown fields and non-finite numbers are errors."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, validate_default=True)


class OmitAtDefault(BaseModel):
    """Mixin: the fields named in ``OMIT_AT_DEFAULT`` are left out of a dump while they hold their default.

    Fields added after the first release are listed here, so a ``config.yaml``
    written for a profile that does not set them stays what it was byte for
    byte (simulated runs reproduce exactly), and reading it back gives the
    same model.
    """

    OMIT_AT_DEFAULT: ClassVar[tuple[str, ...]] = ()

    @model_serializer(mode="wrap")
    def _omit_defaults(self, handler: SerializerFunctionWrapHandler) -> Any:
        data = handler(self)
        if isinstance(data, dict):
            fields = type(self).model_fields
            for name in self.OMIT_AT_DEFAULT:
                if name in data and getattr(self, name) == fields[name].get_default(call_default_factory=True):
                    del data[name]
        return data


def _located(loc: tuple[str | int, ...], message: str, value: Any) -> ValidationError:
    """A validation error at ``loc`` below the field or model being validated (a list item, a section)."""
    return ValidationError.from_exception_data(
        "profile",
        [{"type": PydanticCustomError("profile_check", "{message}", {"message": message}), "loc": loc, "input": value}],
    )


def _nonzero(v: list[float]) -> list[float]:
    if math.sqrt(sum(x * x for x in v)) < 1e-12:
        raise ValueError("axis must be non-zero")
    return v


# --------------------------------------------------------------------- robot


class Geometry(OmitAtDefault, StrictModel):
    """Cable exit points ``b a_i`` (base frame) and anchor points ``p b_i`` (platform frame), m."""

    OMIT_AT_DEFAULT: ClassVar[tuple[str, ...]] = ("pulley_radius_m",)

    exit_points_m: list[Vec3] = Field(description="exit points A_i in F_b, one per cable")
    anchor_points_m: list[Vec3] = Field(description="anchor points B_i in F_p, one per cable")
    pulley_radius_m: NonNegative = Field(
        default=0.0,
        description="radius of the swivelling exit pulleys (m), every cable; 0: point exits. The elastic plant's "
        "cables wrap them (adapters.sim.plant / adapters.hil.plant: elastic); the controller's model keeps point "
        "exits",
    )

    @model_validator(mode="after")
    def _same_count(self) -> Geometry:
        m, n = len(self.exit_points_m), len(self.anchor_points_m)
        if m != n:
            raise ValueError(f"{m} exit points for {n} anchor points: need one of each per cable")
        if m != N_CABLES:
            raise ValueError(
                f"{m} cables: cdprctl runs {N_CABLES}-cable robots (its static-feasibility test needs {N_CABLES})"
            )
        return self

    @field_validator("exit_points_m")
    @classmethod
    def _distinct_exits(cls, points: list[list[float]]) -> list[list[float]]:
        for i, p in enumerate(points):
            for j in range(i):
                if math.dist(p, points[j]) < COINCIDENT_M:
                    raise _located(
                        (i,),
                        f"the same point as exit_points_m[{j}]: two cables cannot leave one "
                        "point (the cable Jacobian is singular)",
                        p,
                    )
        return points

    @field_validator("pulley_radius_m")
    @classmethod
    def _pulleys_fit(cls, radius: float, info: ValidationInfo) -> float:
        points = info.data.get("exit_points_m")
        if radius > 0.0 and points and len(points) > 1:
            # a pulley swivelling about its exit point sweeps a disc of radius 2r: past half the gap it sweeps
            # over the neighbouring exit point
            gap = min(math.dist(p, q) for i, p in enumerate(points) for q in points[:i])
            if 2.0 * radius > gap:
                raise ValueError(
                    f"pulleys of radius {radius:g} m do not fit the frame: two exit points are {gap:g} m apart "
                    "(the radius can be at most half that)"
                )
        return radius

    @field_validator("anchor_points_m")
    @classmethod
    def _anchors_not_on_a_line(cls, points: list[list[float]]) -> list[list[float]]:
        """Anchor points all in one point or on one line leave a rotation of the platform free of every cable."""
        if not points:
            return points
        p0 = points[0]
        far = max(points, key=lambda p: math.dist(p, p0))
        length = math.dist(far, p0)
        if length >= COINCIDENT_M:
            d = [(a - b) / length for a, b in zip(far, p0)]

            def off_line(p: list[float]) -> float:
                v = [a - b for a, b in zip(p, p0)]
                t = sum(x * y for x, y in zip(v, d))
                return math.dist(v, [t * x for x in d])

            if max(map(off_line, points)) >= COINCIDENT_M:
                return points
        where = "in one point" if length < COINCIDENT_M else "on one line"
        raise ValueError(
            f"the anchor points all lie {where}: the platform's rotation about it is held by no cable "
            "(the cable Jacobian is singular)"
        )


class Platform(OmitAtDefault, StrictModel):
    """The moving platform's inertial data."""

    OMIT_AT_DEFAULT: ClassVar[tuple[str, ...]] = ("inertia_kg_m2",)

    mass_kg: Positive
    center_of_mass_m: Vec3 = Field(default=[0.0, 0.0, 0.0], description="in F_p")
    inertia_kg_m2: PositiveVec3 | None = Field(
        default=None,
        description="principal moments of inertia about the centre of mass, along F_p's axes (the dynamic plant, "
        "adapters.sim.plant: dynamic; none: unknown, the dynamic plant refuses)",
    )


class Cables(OmitAtDefault, StrictModel):
    """Cable and winch limits, the low-level controller's response and the cables' axial stiffness."""

    OMIT_AT_DEFAULT: ClassVar[tuple[str, ...]] = ("axial_stiffness_n", "axial_damping_n_s")

    tension_min_n: NonNegative
    tension_max_n: Positive
    max_speed_m_s: Positive = Field(description="cable speed limit, every cable")
    winch_lag_s: NonNegative = Field(description="first-order time constant of the winch velocity loop")
    axial_stiffness_n: Positive | None = Field(
        default=None,
        description="EA (N), every cable: a cable of free length L is a one-sided spring of stiffness EA / L "
        "(the elastic plant, adapters.sim.plant / adapters.hil.plant; none: unknown, the elastic plant refuses)",
    )
    axial_damping_n_s: NonNegative | None = Field(
        default=None,
        description="axial damping (N·s), every cable: a taut cable of free length L adds c·dl/dt with c = this / L "
        "(the dynamic plant; none: undamped cables)",
    )

    @model_validator(mode="after")
    def _ordered(self) -> Cables:
        if self.tension_max_n <= self.tension_min_n:
            raise ValueError("tension_max_n must be larger than tension_min_n")
        return self


class Intrinsics(StrictModel):
    """Pinhole intrinsics (pixels) and OpenCV distortion coefficients."""

    width_px: Annotated[int, Field(gt=0)]
    height_px: Annotated[int, Field(gt=0)]
    fx: Positive
    fy: Positive
    cx: FiniteFloat
    cy: FiniteFloat
    distortion: list[FiniteFloat] = Field(
        default_factory=list, description="OpenCV order k1 k2 p1 p2 [k3 …]; empty = none"
    )

    @field_validator("distortion")
    @classmethod
    def _dist_len(cls, v: list[float]) -> list[float]:
        if len(v) not in (0, 4, 5, 8, 12, 14):
            raise ValueError(f"{len(v)} distortion coefficients: OpenCV takes 4, 5, 8, 12 or 14")
        return v


class CameraProfile(StrictModel):
    """The camera on the platform."""

    intrinsics: Intrinsics
    hand_eye: Pose6 = Field(description="pTc: camera pose in the platform frame")


class TagProfile(StrictModel):
    """The AprilTag the camera servoes on."""

    family: Literal["tag36h11"] = "tag36h11"
    id: Annotated[int, Field(ge=0, le=586, description="the tag36h11 family has 587 tags: 0..586")]
    size_m: Positive = Field(description="side of the black square")


class WorkspaceBox(StrictModel):
    """Axis-aligned box in F_b that the platform (its estimated position) must stay in."""

    min_m: Vec3
    max_m: Vec3

    @model_validator(mode="after")
    def _ordered(self) -> WorkspaceBox:
        if any(lo >= hi for lo, hi in zip(self.min_m, self.max_m)):
            raise ValueError("each component of min_m must be smaller than max_m")
        return self


class MotionLimits(StrictModel):
    """Speeds, accelerations and tolerances of the operator's moves (``hw goto``, ``hw jog``, ``run --goto-start``).

    Cable speeds and accelerations are of the fastest cable; the defaults
    are a tenth of ACROBOT's experiment limit (``cables.max_speed_m_s``,
    0.2 m/s), so a point-to-point move never gets near what an experiment
    may command.
    """

    goto_speed_m_s: Positive = Field(
        default=0.02, description="goto: the fastest cable's speed on the plan's constant-speed part"
    )
    goto_accel_m_s2: Positive = Field(
        default=0.05, description="goto: the fastest cable's acceleration on the plan's ramps"
    )
    gain_per_s: Positive = Field(
        default=4.0, description="goto: cable length feedback gain (1/s) on top of the plan's velocity"
    )
    tolerance_m: Positive = Field(
        default=2e-5, description="goto ends once every cable is this close to its final length"
    )
    settle_timeout_s: Positive = Field(
        default=3.0,
        description="goto: longest wait for the tolerance after the plan's end (then it stops, status timeout)",
    )
    max_tracking_error_m: Positive = Field(
        default=0.01, description="goto and jog: safety stop when a cable is this far from its planned length"
    )
    jog_speed_m_s: Positive = Field(default=0.02, description="jog: the fastest cable's speed may not exceed this")
    jog_max_duration_s: Annotated[float, Field(gt=0, le=2.0, allow_inf_nan=False)] = Field(
        default=2.0, description="jog: longest jog a command may ask for (at most 2 s)"
    )
    jog_accel_m_s2: Positive = Field(
        default=0.05, description="jog: the fastest cable's acceleration on its start and end ramps"
    )


class RobotProfile(OmitAtDefault, StrictModel):
    """A CDPR with its camera and tag: the truth a simulation uses, the model a controller starts from."""

    OMIT_AT_DEFAULT: ClassVar[tuple[str, ...]] = ("motion",)

    name: str
    description: str = ""
    assumptions: dict[str, str] = Field(
        default_factory=dict,
        description="field path (dotted) -> why this value is an assumption rather than a measurement",
    )
    geometry: Geometry
    platform: Platform
    cables: Cables
    camera: CameraProfile
    tag: TagProfile
    workspace: WorkspaceBox | None = Field(
        default=None, description="abort when the platform pose estimate leaves this box (none: no check)"
    )
    adapters: dict[str, AdapterConfig] = Field(
        default_factory=dict,
        description="backend name -> its configuration, the model of its 'kind' (default: the name); "
        "see cdprctl.settings.registry",
    )
    motion: MotionLimits = Field(
        default_factory=MotionLimits,
        description="limits of the operator's moves (hw goto, hw jog), well below the experiment's",
    )

    _typed_adapters = field_validator("adapters", mode="before")(validate_sections)

    @model_validator(mode="after")
    def _faults_name_cables(self) -> RobotProfile:
        m = len(self.geometry.exit_points_m)
        for name, section in self.adapters.items():
            for j, fault in enumerate(getattr(section, "faults", None) or ()):
                cable = getattr(fault, "cable", None)  # a sim fault of one cable (winch_stuck)
                if isinstance(cable, int) and not 1 <= cable <= m:
                    raise _located(
                        ("adapters", name, "faults", j, "cable"), f"cable {cable} does not exist (1..{m})", cable
                    )
        return self

    @model_validator(mode="after")
    def _one_drive_per_cable(self) -> RobotProfile:
        m = len(self.geometry.exit_points_m)
        for name, section in self.adapters.items():
            drives = getattr(section, "drives", None)
            if isinstance(drives, list) and len(drives) != m:  # canopen, hil: one drive per cable
                raise _located(("adapters", name, "drives"), f"{len(drives)} drives for {m} cables", len(drives))
        return self

    @model_validator(mode="after")
    def _assumptions_name_fields(self) -> RobotProfile:
        for path in self.assumptions:
            node: Any = self
            for part in path.split("."):
                if isinstance(node, BaseModel) and part in type(node).model_fields:
                    node = getattr(node, part)
                elif isinstance(node, dict) and part in node:
                    node = node[part]
                else:
                    raise ValueError(f"assumption '{path}' names no field of the profile")
        return self


# ---------------------------------------------------------------------- task


class ClassicSettings(StrictModel):
    """Adaptive gain of the classic controller (eq. 34, ViSP ``vpAdaptiveGain``)."""

    lambda_0: Positive = 2.0
    lambda_inf: Positive = 0.4
    slope_0: Positive = 30.0
    norm: Literal["error_l2", "velocity_inf"] = Field(
        default="error_l2", description="error_l2: x = ||e||_2 (paper); velocity_inf: x = ||L^-1 e||_inf (ViSP vpServo)"
    )


#: eq. 22's average speed of each of the six features (units of the feature per second)
FeatureSpeeds = Annotated[list[Positive], Field(min_length=6, max_length=6)]


def _one_plan_duration(settings: Any) -> Any:
    """A planned controller's section gives its duration one way: ``t_full_s`` or ``average_velocity``."""
    if (settings.t_full_s is None) == (settings.average_velocity is None):
        raise ValueError("give exactly one of t_full_s and average_velocity")
    return settings


class TrackingSettings(StrictModel):
    """The trajectory-tracking controller: gain and planned duration (Algorithm 1)."""

    gain: Positive = 2.0
    t_full_s: Positive | None = Field(default=None, description="duration of the planned feature trajectory")
    average_velocity: FeatureSpeeds | None = Field(
        default=None, description="eq. 22: t_full = max |e_n| / v_n, per feature"
    )

    _one_duration = model_validator(mode="after")(_one_plan_duration)


class SmoothSettings(StrictModel):
    """The smooth controller: a shaped plan (cdprctl.servo.plans), constant gain, optional clamped integral action."""

    shape: Literal["linear", "quintic", "trapezoid", "depth"] = Field(
        default="depth", description="plan shape sigma(t/t_full); depth: slows down as the tag comes close"
    )
    accel_fraction: Annotated[float, Field(gt=0, le=0.5, allow_inf_nan=False)] = Field(
        default=0.25, description="trapezoid: fraction of t_full spent accelerating (and as much decelerating)"
    )
    depth_k: FiniteFloat | None = Field(
        default=None,
        description="depth: sigma = (1 - exp(-k q))/(1 - exp(-k)); default k = ln(Z_init/Z*) measured at the start",
    )
    gain: Positive = 4.0
    integral_gain: NonNegative = Field(default=0.0, description="k_i of the integral of the tracking error (0: off)")
    integral_limit: Positive = Field(
        default=0.05, description="anti-windup: each component of k_i * integral within +-this"
    )
    t_full_s: Positive | None = Field(default=7.0, description="duration of the planned feature trajectory")
    average_velocity: FeatureSpeeds | None = Field(
        default=None, description="eq. 22: t_full = max |e_n| / v_n, per feature (set t_full_s: null)"
    )

    _one_duration = model_validator(mode="after")(_one_plan_duration)


class SafetySettings(OmitAtDefault, StrictModel):
    """What the run loop tolerates before it stops the robot (README: Safety and failure behaviour)."""

    OMIT_AT_DEFAULT: ClassVar[tuple[str, ...]] = ("min_taut_cables", "taut_above_n", "max_slack_m", "tension_periods")

    tag_loss_timeout_s: NonNegative = Field(
        default=0.5, description="hold still while the tag is not seen or rejected; abort after this long"
    )
    max_measurement_age_s: Positive = Field(
        default=0.25,
        description="a measurement whose timestamp has not advanced for this long is stale (a frozen camera)",
    )
    max_feature_jump: Positive = Field(
        default=0.05,
        description="reject a measurement whose features moved more than this (max-norm) since the last accepted one",
    )
    divergence_margin: Positive = Field(
        default=0.05, description="diverging: ||s - s*_fin|| above its running minimum by more than this ..."
    )
    divergence_time_s: Positive = Field(default=2.0, description="... for longer than this: abort")
    # the tension guard: only where the winches report tensions (the elastic plant; drives reading 0x6077)
    min_taut_cables: Annotated[int, Field(ge=0, le=N_CABLES)] = Field(
        default=6,
        description="stop when fewer cables than this are taut: with fewer than six the platform is no longer "
        "fully constrained and can swing",
    )
    taut_above_n: NonNegative = Field(
        default=0.0,
        description="a cable is taut when its tension is above this (0: stretched at all; the paper's runs on the "
        "elastic plant hold a sixth cable below cables.tension_min_n for seconds); raise it for tensions "
        "measured with an offset",
    )
    max_slack_m: Positive = Field(
        default=0.05,
        description="stop when a slack cable's paid-out length exceeds its geometric length by more than this "
        "(geometric: the truth's in simulation, the model's at the pose estimate on hardware; "
        "cdprctl.runner.safety.TensionGuard)",
    )
    tension_periods: Annotated[int, Field(ge=1, le=1000)] = Field(
        default=3,
        description="a tension condition (too few taut cables, a tension above cables.tension_max_n, a slack "
        "above max_slack_m) stops the run once it has held for this many control periods in a row",
    )


class StopSettings(StrictModel):
    """When a run ends."""

    threshold: Positive = Field(description="converged when ||s - s*_fin||_2 is below this")
    timeout_s: Positive


#: the pose estimators (cdprctl.servo.estimation.names(); a test checks they agree)
EstimatorName = Literal["integrate", "kinematics", "fused"]


class KinematicsEstimatorSettings(StrictModel):
    """The forward geometric model from the measured cable lengths (cdprctl.geometry.forward)."""

    max_iterations: Annotated[int, Field(ge=1, le=1000)] = Field(
        default=20, description="Levenberg-Marquardt iterations per solve at most"
    )
    step_tolerance: Positive = Field(
        default=1e-6, description="converged when a step is shorter (norm of the twist, m and rad)"
    )
    max_rms_residual_m: Positive = Field(
        default=0.01,
        description=(
            "a solution whose RMS length residual is above this is rejected (a slack cable, an encoder fault); "
            "on the acrobot V2's 5 mm geometry errors leave up to 4 mm, one cable off by 5 cm 7-10 mm"
        ),
    )
    max_condition: Positive = Field(
        default=1e4,
        description=("a solution where cond(A) is above this is rejected (a pose the lengths do not pin down)"),
    )


class FusedEstimatorSettings(StrictModel):
    """The error-state Kalman filter on SE(3) combining the cable-length pose and the camera's view of the tag.

    The tag's base pose is the task's ``tag_pose_base``, taken as known; its
    uncertainty belongs in the camera's sigmas. All sigmas are 1 sigma.
    """

    initial_translation_sigma_m: Positive = Field(default=0.2, description="initial pose estimate, per axis")
    initial_rotation_sigma_deg: Positive = Field(default=10.0, description="initial pose estimate, per axis")
    hand_eye_translation_sigma_m: NonNegative = Field(
        default=0.05, description=("hand-eye pTc, per axis: the filter estimates its error (0: taken as exact)")
    )
    hand_eye_rotation_sigma_deg: NonNegative = Field(default=15.0, description="hand-eye pTc, per axis")
    cable_length_sigma_m: Positive = Field(
        default=0.002, description=("each cable length against the model's geometry: encoder noise and geometry errors")
    )
    camera_translation_sigma_m: Positive = Field(
        default=0.002, description="camera position from the tag, per axis (F_c)"
    )
    camera_rotation_sigma_deg: Positive = Field(default=0.2, description="camera orientation from the tag, per axis")
    process_translation_m_s: Positive = Field(
        default=0.02,
        description=("random walk of the pose about the integrated twist, per axis, m per square root of s"),
    )
    process_rotation_deg_s: Positive = Field(
        default=2.0, description="the same for the orientation, deg per square root of s"
    )
    gate_chi2: Positive = Field(
        default=22.46,
        description=("a camera update whose normalized innovation squared exceeds this is rejected (6 dof, 0.999)"),
    )
    correct_hand_eye: bool = Field(
        default=True,
        description=(
            "the controller maps camera twists to platform twists (A_d, eq. 15) with the filter's hand-eye estimate"
        ),
    )


class EstimationSettings(StrictModel):
    """Settings of the pose estimators that have any (the ``estimator`` field picks one)."""

    kinematics: KinematicsEstimatorSettings = Field(default_factory=KinematicsEstimatorSettings)
    fused: FusedEstimatorSettings = Field(default_factory=FusedEstimatorSettings)


class TaskProfile(StrictModel):
    """An experiment: where the platform starts, where the tag is, what the camera must see."""

    name: str
    description: str = ""
    dt_s: Annotated[float, Field(ge=1e-4, le=1.0, allow_inf_nan=False)] = Field(
        description="control period (0.1 ms to 1 s)"
    )
    initial_platform_pose: Pose6 = Field(description="bTp at start (truth in simulation)")
    goal_platform_pose: Pose6 = Field(
        description="bTp* for reference and workspace checks; not used by the control law"
    )
    tag_pose_base: Pose6 = Field(description="bTo: where the tag lies in the base frame")
    desired_tag_pose_camera: Pose6 = Field(description="c*To: the tag pose the camera must reach")
    desired_tag_center: Vec2 | None = Field(
        default=None, description="o* (normalized); default: the projection of the desired tag pose"
    )
    classic: ClassicSettings = Field(default_factory=ClassicSettings)
    tracking: TrackingSettings
    smooth: SmoothSettings = Field(default_factory=SmoothSettings)
    stop: StopSettings
    safety: SafetySettings = Field(default_factory=SafetySettings)
    estimator: EstimatorName = Field(
        default="integrate",
        description=(
            "the platform pose estimate: integrate (eq. 33, the paper), kinematics (forward model from the cable "
            "lengths) or fused (cable lengths and camera, Kalman filter)"
        ),
    )
    estimation: EstimationSettings = Field(default_factory=EstimationSettings)

    @model_serializer(mode="wrap")
    def _omit_default_estimator(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        # added after runs were published: a run with the paper's estimator writes the config (and the
        # log that embeds it) it wrote before, byte for byte; any other estimator records its settings
        data: dict[str, Any] = handler(self)
        if data.get("estimator") == "integrate" and self.estimation == EstimationSettings():
            data.pop("estimator", None)
            data.pop("estimation", None)
        return data

    @model_validator(mode="after")
    def _bounded_run(self) -> TaskProfile:
        if self.stop.timeout_s / self.dt_s > MAX_ITERATIONS:
            raise ValueError(
                f"stop.timeout_s / dt_s = {self.stop.timeout_s / self.dt_s:.3g} iterations; "
                f"at most {MAX_ITERATIONS:g} per run"
            )
        return self

    @model_validator(mode="after")
    def _center_consistent(self) -> TaskProfile:
        x, y, z = self.desired_tag_pose_camera[:3]
        if z <= 0:
            raise ValueError("desired_tag_pose_camera must put the tag in front of the camera (z > 0)")
        if self.desired_tag_center is not None:
            if abs(self.desired_tag_center[0] - x / z) > 1e-3 or abs(self.desired_tag_center[1] - y / z) > 1e-3:
                raise ValueError(
                    f"desired_tag_center {self.desired_tag_center} disagrees with the projection "
                    f"[{x / z:.4f}, {y / z:.4f}] of desired_tag_pose_camera"
                )
        return self

    @property
    def desired_center(self) -> tuple[float, float]:
        """o* in normalized coordinates."""
        if self.desired_tag_center is not None:
            return (self.desired_tag_center[0], self.desired_tag_center[1])
        x, y, z = self.desired_tag_pose_camera[:3]
        return (x / z, y / z)


# -------------------------------------------------------------- perturbation


class PoseOffset(StrictModel):
    """A translation along and a rotation about fixed axes."""

    translation_m: NonNegative = 0.0
    translation_axis: Vec3 = [1.0, 0.0, 0.0]
    rotation_deg: Annotated[float, Field(ge=-180, le=180, allow_inf_nan=False)] = 0.0
    rotation_axis: Vec3 = [0.0, 0.0, 1.0]

    _axes_nonzero = field_validator("translation_axis", "rotation_axis")(_nonzero)


class GeometryOffset(StrictModel):
    """Each exit and anchor point moved this far in a random (seeded) direction."""

    exit_point_m: NonNegative = 0.0
    anchor_point_m: NonNegative = 0.0


class PerturbationProfile(StrictModel):
    """How the controller's estimates differ from the truth (docs/conventions.md, perturbations)."""

    name: str
    description: str = ""
    initial_pose: PoseOffset = Field(
        default_factory=PoseOffset, description="estimate of the initial bTp: translation in F_b, bR^p = R(u, θ)·bRp"
    )
    hand_eye: PoseOffset = Field(
        default_factory=PoseOffset, description="estimate of pTc: pR^c = R(u, θ)·pRc, pt^c = ptc + δu (F_p)"
    )
    geometry: GeometryOffset = Field(default_factory=GeometryOffset)


# ------------------------------------------------------------ workspace bounds


class Magnitudes(StrictModel):
    """Bound magnitudes of one rigid offset: translation along and rotation about any axis."""

    translation_m: NonNegative = 0.0
    rotation_deg: Annotated[float, Field(ge=0, le=180, allow_inf_nan=False)] = 0.0


class GeometryBounds(StrictModel):
    """Each exit / anchor point moved this far in a direction of its own (seeded)."""

    exit_point_m: NonNegative = 0.0
    anchor_point_m: NonNegative = 0.0


class OrientationSet(StrictModel):
    """The platform orientations every position is checked at (module doc)."""

    max_rotation_deg: Annotated[float, Field(ge=0, le=180, allow_inf_nan=False)] = 0.0
    axes: Annotated[int, Field(ge=1)] = 20
    levels: Annotated[int, Field(ge=1)] = 1
    base_deg: Vec3 = Field(default=[0.0, 0.0, 0.0], description="[rx, ry, rz] deg, R = Rx·Ry·Rz")


class BoundsProfile(StrictModel):
    """Perturbation bounds D of eq. 31 with the orientation set and sampling of a workspace map."""

    name: str
    description: str = ""
    pose_estimate: Magnitudes = Field(
        default_factory=Magnitudes,
        description="error of the platform pose estimate bT^p (initial pose / dead reckoning)",
    )
    hand_eye: Magnitudes = Field(default_factory=Magnitudes, description="error of the hand-eye estimate pT^c")
    geometry: GeometryBounds = Field(default_factory=GeometryBounds)
    orientations: OrientationSet = Field(default_factory=OrientationSet)
    samples: Annotated[int, Field(ge=1)] = Field(default=256, description="perturbation directions sampled (Halton)")
    seed: Annotated[int, Field(ge=0)] = Field(default=0, description="seed of the geometry directions")
    criterion: Literal["pi", "camera"] = Field(
        default="pi",
        description="pi: sym(Π) > 0 (eq. 27 literally); camera: sym(L_s⁻¹ Π L_s) > 0 (see cdprctl.workspace.stability)",
    )
    tension_min_n: NonNegative | None = Field(default=None, description="overrides the robot's cables.tension_min_n")
    tension_max_n: Positive | None = Field(default=None, description="overrides the robot's cables.tension_max_n")

    @model_validator(mode="after")
    def _ordered(self) -> BoundsProfile:
        if (
            self.tension_min_n is not None
            and self.tension_max_n is not None
            and self.tension_max_n <= self.tension_min_n
        ):
            raise ValueError("tension_max_n must be larger than tension_min_n")
        return self


MODELS: dict[str, type[StrictModel]] = {
    "robot": RobotProfile,
    "task": TaskProfile,
    "perturbation": PerturbationProfile,
    "bounds": BoundsProfile,
}  # bounds: the workspace maps' (not a run's)
KINDS: tuple[str, ...] = tuple(MODELS)  #: every profile kind, in listing order


# ------------------------------------------------------------------- loading


def shipped_dir(kind: str) -> Path:
    """Folder of the shipped profiles of one kind."""
    return Path(str(resources.files("cdprctl_profiles"))) / kind


def shipped_names(kind: str) -> list[str]:
    """Names of the shipped profiles of one kind."""
    d = shipped_dir(kind)
    return sorted(p.stem for p in d.glob("*.yaml")) if d.is_dir() else []


def resolve_path(kind: str, name_or_path: str | Path) -> Path:
    """The file a profile name or path refers to (shipped names win over relative paths without a suffix)."""
    text = str(name_or_path)
    if kind not in MODELS:
        raise ProfileError(f"unknown profile kind '{kind}' (one of {', '.join(KINDS)})")
    candidate = shipped_dir(kind) / f"{text}.yaml"
    if "/" not in text and not text.endswith((".yaml", ".yml")) and candidate.is_file():
        return candidate
    p = Path(text)
    if p.suffix in (".yaml", ".yml") or "/" in text or p.exists():
        return p
    names = ", ".join(shipped_names(kind)) or "none"
    others = [k for k in KINDS if k != kind and text in shipped_names(k)]
    hint = "".join(f"; '{text}' is a shipped {k} profile: --kind {k}" for k in others)
    raise ProfileError(f"unknown {kind} profile '{text}' (shipped: {names}; or give a path to a .yaml file{hint})")


def validate(kind: str, data: Any, file: str | Path | None = None) -> StrictModel:
    """Validate already-parsed data as a profile of ``kind``."""
    model = MODELS[kind]
    if not isinstance(data, dict):
        raise ProfileError(f"expected a mapping of {kind} profile fields, got {type(data).__name__}", file=file)
    try:
        profile = model.model_validate(data)
    except ValidationError as exc:
        raise validation_error(exc, file) from None
    refuse_boolean_numbers(data, profile, file)
    return profile


def refuse_boolean_numbers(data: Any, model: BaseModel, file: str | Path | None = None) -> None:
    """Refuse a ``true``/``yes`` that validation read as a number (:mod:`cdprctl.settings.strict`)."""
    from .strict import boolean_as_number

    loc = boolean_as_number(data, model)
    if loc is not None:
        raise ProfileError("must be a number, not a boolean (true/false, yes/no)", file=file, field=format_loc(loc))


#: Fields of a robot profile's adapter sections that name a file: a relative path is the profile's folder's.
FILE_FIELDS: tuple[str, ...] = ("state_file",)


def resolve_relative_files(data: Any, folder: Path) -> Any:
    """A robot profile's data with every relative :data:`FILE_FIELDS` path of its adapter sections made
    absolute against ``folder`` (the profile file's), so that it does not depend on the current folder."""
    adapters = data.get("adapters") if isinstance(data, dict) else None
    if not isinstance(adapters, dict):
        return data
    for section in adapters.values():
        if not isinstance(section, dict):
            continue
        for name in FILE_FIELDS:
            value = section.get(name)
            if isinstance(value, str) and value and not Path(value).expanduser().is_absolute():
                section[name] = str((folder / value).resolve())
    return data


def load(kind: str, name_or_path: str | Path) -> StrictModel:
    """Load a profile of ``kind`` (one of :data:`KINDS`) by shipped name or path.

    In a robot profile, a relative ``state_file`` is taken relative to the profile's folder.
    """
    path = resolve_path(kind, name_or_path)
    data = read_yaml(path)
    if kind == "robot":
        data = resolve_relative_files(data, path.parent)
    return validate(kind, data, file=path)


def load_robot(name_or_path: str | Path) -> RobotProfile:
    """Load a robot profile."""
    return load("robot", name_or_path)  # type: ignore[return-value]


def load_task(name_or_path: str | Path) -> TaskProfile:
    """Load a task profile."""
    return load("task", name_or_path)  # type: ignore[return-value]


def load_perturbation(name_or_path: str | Path) -> PerturbationProfile:
    """Load a perturbation profile."""
    return load("perturbation", name_or_path)  # type: ignore[return-value]


def detect_kind(data: Any) -> str | None:
    """Guess which kind a parsed file is by its fields (for ``profiles validate``)."""
    if not isinstance(data, dict):
        return None
    keys = set(data)
    if {"robot", "task", "perturbation"} <= keys:
        return "run"
    if {"cables", "camera", "tag"} & keys:
        return "robot"
    if {"dt_s", "initial_platform_pose", "stop", "tracking"} & keys:
        return "task"
    if {"pose_estimate", "orientations", "samples", "criterion"} & keys:  # before perturbation: shares hand_eye
        return "bounds"
    if {"initial_pose", "hand_eye", "geometry"} & keys:
        return "perturbation"
    return None
