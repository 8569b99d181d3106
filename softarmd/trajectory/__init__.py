"""Reference trajectories of the paper (circle, 3D star, waypoints) and reachability checks."""

from softarmd.trajectory.limits import (
    ReferenceLimitError,
    ReferenceLimits,
    check_reference,
    check_waypoint_request,
)
from softarmd.trajectory.paths import (
    SPEEDS,
    Trajectory,
    approach_duration_s,
    circle,
    paper_trajectory,
    star,
    star_vertices,
    waypoints,
)
from softarmd.trajectory.workspace import (
    PlanCancelled,
    UnreachableError,
    check_reachable,
    inverse_kinematics,
)

__all__ = [
    "SPEEDS",
    "PlanCancelled",
    "ReferenceLimitError",
    "ReferenceLimits",
    "Trajectory",
    "UnreachableError",
    "approach_duration_s",
    "check_reachable",
    "check_reference",
    "check_waypoint_request",
    "circle",
    "inverse_kinematics",
    "paper_trajectory",
    "star",
    "star_vertices",
    "waypoints",
]
