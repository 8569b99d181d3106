"""Reference trajectories: the trapezoidal timing law, the paper's circle and star, waypoints,
and the reachability check."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from softarmd.model import ArmModel, ArmParams
from softarmd.trajectory import (
    SPEEDS,
    ReferenceLimitError,
    ReferenceLimits,
    Trajectory,
    UnreachableError,
    check_reachable,
    check_reference,
    check_waypoint_request,
    circle,
    star,
    star_vertices,
    waypoints,
)
from softarmd.trajectory.paths import CIRCLE_HEIGHT_M, CIRCLE_RADIUS_M, bowl_z
from softarmd.trajectory.timing import min_jerk, trapezoid

# The arm hangs: base z along the arm points down in the world (sim_loop.BASE_ROTATION).
BASE_ROTATION = np.diag([1.0, -1.0, -1.0])


@pytest.fixture(scope="module")
def model() -> ArmModel:
    return ArmModel(ArmParams.paper())


@pytest.mark.parametrize(("length", "v_max", "a_max"),
                         [(0.5, 0.05, 0.01), (1.5, 0.11, 0.05), (0.01, 0.11, 0.01),
                          (0.2, 0.11, 0.01)])
def test_trapezoid_respects_limits_and_length(length: float, v_max: float, a_max: float) -> None:
    dt = 1e-3
    s = trapezoid(length, v_max, a_max, dt)
    v = np.diff(s) / dt
    a = np.diff(v) / dt
    assert s[0] == 0.0 and s[-1] == pytest.approx(length, abs=1e-12)
    assert (v >= -1e-12).all()
    peak = min(v_max, math.sqrt(length * a_max))  # triangular when v_max is out of reach
    assert v.max() <= peak * (1 + 1e-6)
    assert v.max() >= peak * (1 - 0.02)
    # The last sample is clipped to the exact end time, so its step is shorter: skip it.
    assert np.abs(a[:-1]).max() <= a_max * (1 + 1e-6)
    duration = length / peak + peak / a_max
    assert (len(s) - 1) * dt == pytest.approx(duration, abs=dt)


def test_trapezoid_acceleration_phases() -> None:
    # 0.5 m at 0.05 m/s, 0.01 m/s^2: 5 s ramp, 5 s cruise, 5 s ramp.
    dt = 1e-3
    s = trapezoid(0.5, 0.05, 0.01, dt)
    t = np.arange(len(s)) * dt
    v = np.gradient(s, dt)
    assert t[-1] == pytest.approx(15.0, abs=dt)
    np.testing.assert_allclose(v[(t > 5.01) & (t < 9.99)], 0.05, rtol=1e-6)
    np.testing.assert_allclose(s[t < 5.0], 0.005 * t[t < 5.0] ** 2, atol=1e-12)
    assert trapezoid(0.0, 0.05, 0.01, dt).tolist() == [0.0]


def test_min_jerk_is_rest_to_rest() -> None:
    tau = min_jerk(2.0, 1e-3)
    assert tau[0] == 0.0 and tau[-1] == pytest.approx(1.0)
    v = np.gradient(tau, 1e-3)
    assert abs(v[0]) < 1e-5 and abs(v[-1]) < 1e-5
    assert v.max() == pytest.approx(1.875 / 2.0, rel=1e-3)


@pytest.mark.parametrize("speed", ["low", "high"])
def test_circle_radius_height_speed(speed: str) -> None:
    tr = circle(speed)
    v_max, a_max = SPEEDS["circle"][speed]
    path = tr.x[tr.index(tr.path_start_s):]
    r = np.hypot(path[:, 0], path[:, 1])
    np.testing.assert_allclose(r, CIRCLE_RADIUS_M, atol=1e-6)
    np.testing.assert_allclose(path[:, 2], CIRCLE_HEIGHT_M, atol=1e-12)
    assert r.max() == pytest.approx(0.12)
    speed_path = np.linalg.norm(tr.v[tr.index(tr.path_start_s):], axis=1)
    assert speed_path.max() <= v_max * 1.01
    # Two counter-clockwise laps, ending where it started, at rest.
    ang = np.unwrap(np.arctan2(path[:, 1], path[:, 0]))
    assert ang[-1] - ang[0] == pytest.approx(4 * math.pi, abs=1e-3)
    np.testing.assert_allclose(path[-1], path[0], atol=1e-6)
    np.testing.assert_allclose(tr.v[-1], 0.0)
    # Path length / timing: 2 laps of 2 pi 12 cm under the trapezoid.
    length = 4 * math.pi * 0.12
    peak = min(v_max, math.sqrt(length * a_max))
    assert tr.duration_s - tr.path_start_s == pytest.approx(length / peak + peak / a_max, abs=0.01)


def test_circle_starts_at_rest_from_the_hanging_pose() -> None:
    tr = circle("low")
    np.testing.assert_allclose(tr.x[0], [0, 0, -0.27])
    np.testing.assert_allclose(tr.v[0], 0.0)
    np.testing.assert_allclose(tr.sample(tr.path_start_s)[:3], [0.12, 0, CIRCLE_HEIGHT_M],
                               atol=1e-4)


def test_star_vertices_on_fourteen_centimetres() -> None:
    v = star_vertices()
    assert v.shape == (6, 3)
    np.testing.assert_allclose(np.hypot(v[:, 0], v[:, 1]), 0.14, atol=1e-15)
    ang = np.degrees(np.arctan2(v[:, 1], v[:, 0])) % 360
    np.testing.assert_allclose(ang, (90 + 144 * np.arange(6)) % 360, atol=1e-9)
    np.testing.assert_allclose(v[-1], v[0], atol=1e-15)  # a closed pentagram
    np.testing.assert_allclose(v[:, 2], bowl_z(0.14))


@pytest.mark.parametrize("speed", ["low", "high"])
def test_star_passes_every_vertex_at_rest_and_stays_on_the_bowl(speed: str) -> None:
    tr = star(speed)
    v_max, _ = SPEEDS["star"][speed]
    i0 = tr.index(tr.path_start_s)
    path, vel = tr.x[i0:], tr.v[i0:]
    for vert in star_vertices():
        d = np.linalg.norm(path - vert, axis=1)
        k = int(d.argmin())
        assert d[k] < 1e-6
        assert np.linalg.norm(vel[k]) < 1e-3  # each edge is rest to rest
    np.testing.assert_allclose(path[:, 2], bowl_z(np.hypot(path[:, 0], path[:, 1])), atol=1e-9)
    assert np.linalg.norm(vel, axis=1).max() <= v_max * 1.05  # 3D arc a little longer than xy
    r = np.hypot(path[:, 0], path[:, 1])
    assert r.max() == pytest.approx(0.14, abs=1e-9)
    assert r.min() < 0.06  # pentagram edges pass near the centre


def test_sampling_holds_the_ends_and_frames_round_trip() -> None:
    tr = waypoints(np.array([[0.05, 0.0, -0.25]]), np.array([0.0]))
    out = np.zeros(9)
    tr.sample_into(-5.0, out)
    np.testing.assert_allclose(out, tr.table[0])
    tr.sample_into(1e6, out)
    np.testing.assert_allclose(out, tr.table[-1])
    base = tr.to_base(BASE_ROTATION, np.array([0.0, 0.0, 0.1]))
    assert base.frame == "base"
    back = base.transformed(BASE_ROTATION, np.array([0.0, 0.0, 0.1]), "world")
    np.testing.assert_allclose(back.x, tr.x, atol=1e-15)
    np.testing.assert_allclose(back.a, tr.a, atol=1e-12)
    # The hanging straight tip, in the base frame, is 27 cm along +z.
    np.testing.assert_allclose(tr.to_base(BASE_ROTATION, np.zeros(3)).x[0], [0, 0, 0.27])


def test_waypoints_reach_each_point_at_its_time() -> None:
    pts = np.array([[0.05, 0.0, -0.25], [0.0, 0.08, -0.24], [-0.06, 0.0, -0.25]])
    times = np.array([0.5, 3.0, 6.0])
    tr = waypoints(pts, times)
    for p, t in zip(pts, times, strict=True):
        np.testing.assert_allclose(tr.sample(tr.path_start_s + t)[:3], p, atol=1e-9)
        np.testing.assert_allclose(tr.sample(tr.path_start_s + t)[3:6], 0.0, atol=1e-3)


@pytest.mark.parametrize(("points", "times", "message"), [
    (np.zeros((2, 2)), np.array([0.0, 1.0]), r"points must be an \(N, 3\) array"),
    (np.zeros(3), np.array([0.0]), r"points must be an \(N, 3\) array"),
    (np.zeros((2, 3)), np.array([0.0]), "need one time per point"),
    (np.array([[0, 0, math.nan], [0, 0, -0.2]]), np.array([0.0, 1.0]), "must be finite"),
    (np.zeros((2, 3)), np.array([0.0, math.inf]), "must be finite"),
    (np.zeros((2, 3)), np.array([1.0, 1.0]), "strictly increasing"),
    (np.zeros((2, 3)), np.array([2.0, 1.0]), "strictly increasing"),
    (np.zeros((2, 3)), np.array([-1.0, 1.0]), ">= 0"),
])
def test_waypoint_validation(points: np.ndarray, times: np.ndarray, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        waypoints(points, times)


def test_speed_validation() -> None:
    with pytest.raises(ValueError, match="speed: must be one of"):
        circle("medium")
    with pytest.raises(ValueError, match="v_max/a_max"):
        star("low", v_max=-0.1)
    with pytest.raises(ValueError, match="v_max/a_max"):
        circle("low", a_max=math.nan)


def test_paper_paths_are_reachable(model: ArmModel) -> None:
    tr = circle("low").to_base(BASE_ROTATION, np.zeros(3))
    qs = check_reachable(tr, model, stride_s=2.0)
    assert len(qs) > 10
    for q in qs[-3:]:
        assert np.isfinite(q).all()


def test_unreachable_target_raises_with_a_clear_message(model: ArmModel) -> None:
    far = np.array([[0.05, 0.0, -0.25], [0.30, 0.0, -0.10]])  # 32 cm from the base: > 27 cm
    tr = waypoints(far, np.array([0.0, 4.0]), name="far-point").to_base(BASE_ROTATION,
                                                                          np.zeros(3))
    with pytest.raises(UnreachableError) as err:
        check_reachable(tr, model, stride_s=0.5)
    msg = str(err.value)
    assert msg.startswith("far-point: the point")
    assert "outside the reachable workspace" in msg
    assert "mm away" in msg
    assert isinstance(err.value, ValueError)  # callers catching ValueError see it too
    with pytest.raises(ValueError, match="base frame"):
        check_reachable(waypoints(far[:1], np.array([0.0])), model)


# -- issue 8 item 2: every tabulated row is checked; reference limits -----------------------

_HOLD_BASE = waypoints(np.array([[0.05, 0.0, -0.25]]), np.array([0.5]),
                       name="hold").to_base(BASE_ROTATION, np.zeros(3))


@settings(max_examples=12, deadline=None)
@given(row=st.integers(0, len(_HOLD_BASE.x) - 1), out_m=st.floats(0.01, 0.3))
def test_one_unreachable_row_anywhere_is_found(model: ArmModel, row: int, out_m: float) -> None:
    # A single row pushed radially outwards beyond the arm's length, between any two strides.
    x = _HOLD_BASE.x.copy()
    x[row] = x[row] / np.linalg.norm(x[row]) * (0.27 + out_m)
    tr = Trajectory("spike", _HOLD_BASE.dt, x, _HOLD_BASE.v, _HOLD_BASE.a, 0.0, "base")
    with pytest.raises(UnreachableError, match=f"t = {row * tr.dt:.3f} s"):
        check_reachable(tr, model, stride_s=0.25)


def test_paper_trajectories_are_within_the_default_limits() -> None:
    lim = ReferenceLimits()
    for make in (circle, star):
        for speed in ("low", "high"):
            check_reference(make(speed), lim)


@settings(max_examples=60, deadline=None)
@given(d_m=st.floats(0.001, 0.3), dt_s=st.floats(0.002, 10.0))
def test_a_waypoint_segment_passes_iff_its_peaks_are_within_the_limits(d_m: float,
                                                                       dt_s: float) -> None:
    lim = ReferenceLimits()
    pts = np.array([[0.0, 0.0, -0.25], [d_m, 0.0, -0.25]])
    ts = np.array([1.0, 1.0 + dt_s])
    v, a = 1.875 * d_m / dt_s, 5.7735 * d_m / dt_s**2
    admitted = v <= lim.speed_max_m_s and a <= lim.accel_max_m_s2 * (1 - 1e-4)
    if v > lim.speed_max_m_s * (1 + 1e-6) or a > lim.accel_max_m_s2 * (1 + 1e-4):
        with pytest.raises(ReferenceLimitError, match=r"limits\.reference_"):
            check_waypoint_request(pts, ts, 3.0, lim)
    elif admitted:
        check_waypoint_request(pts, ts, 3.0, lim)
        # The tabulated reference agrees with the analytic peaks.
        check_reference(waypoints(pts, ts, rest=pts[0]), lim)


def test_duration_and_count_limits_name_their_config_fields() -> None:
    lim = ReferenceLimits(duration_max_s=10.0, waypoints_max=3)
    pts = np.array([[0.0, 0.0, -0.25]] * 4)
    with pytest.raises(ReferenceLimitError, match=r"limits\.waypoints_max"):
        check_waypoint_request(pts, np.arange(4.0), 3.0, lim)
    with pytest.raises(ReferenceLimitError, match=r"limits\.trajectory_duration_max_s"):
        check_waypoint_request(pts[:2], np.array([0.0, 8.0]), 3.0, lim)
    with pytest.raises(ReferenceLimitError, match=r"limits\.trajectory_duration_max_s"):
        check_reference(circle("low"), lim)


def test_a_trajectory_crosses_processes_as_its_table() -> None:
    tr = circle("high")
    back = pickle.loads(pickle.dumps(tr))
    np.testing.assert_array_equal(back.table, tr.table)
    np.testing.assert_array_equal(back.v, tr.v)
    assert back.x.base is back.table and back.path_start_s == tr.path_start_s
    assert len(pickle.dumps(tr)) < 1.1 * tr.table.nbytes
