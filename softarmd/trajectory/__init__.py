"""Reference trajectories of the paper (circle, 3D star, waypoints) and reachability checks."""

from softarmd.trajectory.paths import (
    SPEEDS,
    Trajectory,
    circle,
    paper_trajectory,
    star,
    star_vertices,
    waypoints,
)
from softarmd.trajectory.workspace import UnreachableError, check_reachable, inverse_kinematics

__all__ = [
    "SPEEDS",
    "Trajectory",
    "UnreachableError",
    "check_reachable",
    "circle",
    "inverse_kinematics",
    "paper_trajectory",
    "star",
    "star_vertices",
    "waypoints",
]
