"""Workspaces of paper §V: static feasible (SFW, eq. 30), control stability (CSW, eq. 31) and FC (eq. 32).

The package's modules, by what they hold: :mod:`.sfw` (tension feasibility
and slack), :mod:`.stability` (the criterion Π, batched over poses and
perturbations), :mod:`.pointsets` (the deterministic point sets),
:mod:`.bounds` (perturbation bounds), :mod:`.grid` (the grid and the
orientation set), :mod:`.maps` (maps and single-pose checks) and
:mod:`.writers` (points.csv, PLY, figures). The names below are the public
API that ``cdprctl workspace``, the run command's pose check and the Dask
evaluator use.
"""

from ..settings.profiles import BoundsProfile, OrientationSet
from .bounds import bounds_from_perturbation, load_bounds, perturbation_bounds, perturbations_for, shipped_bounds
from .budget import BLOCK_POSES, MapBudget, check_budget, estimate_seconds, map_budget, orientation_count
from .grid import DEFAULT_GRID, MAX_COORD_M, Grid, orientation_set, parse_grid, parse_orientations
from .maps import (
    KINDS,
    PoseResults,
    RobotModel,
    WorkspaceMap,
    blocks,
    check_pose,
    check_run_poses,
    compute_map,
    concat_results,
    evaluate,
    progress_evaluator,
)
from .sfw import GRAVITY, gravity_wrench, sfw_feasible, sfw_lp, sfw_slack, sfw_slack_lp, tension_polygon
from .writers import points_table, write_csv, write_figures, write_ply

__all__ = [
    "BLOCK_POSES",
    "MapBudget",
    "check_budget",
    "estimate_seconds",
    "map_budget",
    "orientation_count",
    "BoundsProfile",
    "OrientationSet",
    "blocks",
    "bounds_from_perturbation",
    "check_pose",
    "check_run_poses",
    "compute_map",
    "concat_results",
    "DEFAULT_GRID",
    "evaluate",
    "GRAVITY",
    "gravity_wrench",
    "Grid",
    "KINDS",
    "load_bounds",
    "MAX_COORD_M",
    "orientation_set",
    "parse_grid",
    "parse_orientations",
    "perturbation_bounds",
    "perturbations_for",
    "points_table",
    "PoseResults",
    "progress_evaluator",
    "RobotModel",
    "sfw_feasible",
    "sfw_lp",
    "sfw_slack",
    "sfw_slack_lp",
    "shipped_bounds",
    "tension_polygon",
    "WorkspaceMap",
    "write_csv",
    "write_figures",
    "write_ply",
]
