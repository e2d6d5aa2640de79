"""Kinematics: robot models from example-robot-data, trajectory IK, skill-space placement."""

from .ik import IKResult, reference_path, solve_trajectory, time_ik
from .placement import TOOL_MODES, Placement
from .robot import (
    ROBOT_MODELS_ENV,
    IKSettings,
    Robot,
    available_robots,
    default_models_dir,
    load_robot,
)

__all__ = [
    "ROBOT_MODELS_ENV",
    "TOOL_MODES",
    "IKResult",
    "IKSettings",
    "Placement",
    "Robot",
    "available_robots",
    "default_models_dir",
    "load_robot",
    "reference_path",
    "solve_trajectory",
    "time_ik",
]
