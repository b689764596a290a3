"""bench.motion_time: the S-curve lower bound against closed forms and a simulation, and the
anatomy of retimed straight-line trajectories (motion time never below its bounds)."""

import numpy as np
import pytest

import jaxmotion as jm
from bench.motion_time import anatomy, endpoint_bound, s_curve_time, summary
from jaxmotion.planning import trajectory as tr

V, A, J = 2.175, 15.0, 500.0


def test_s_curve_closed_forms():
    # long move: two full ramps (v / a + a / j each) and a cruise
    for d in (1.0, 2.5, 4.0):
        assert s_curve_time(d, V, A, J) == pytest.approx(d / V + V / A + A / J, rel=1e-12)
    # tiny move: jerk phases only, d = 2 v sqrt(v / j) at peak speed v, T = 4 sqrt(v / j)
    d = 1e-4
    v = (d * d * J / 4.0) ** (1.0 / 3.0)
    assert s_curve_time(d, V, A, J) == pytest.approx(4.0 * np.sqrt(v / J), rel=1e-9)
    assert s_curve_time(0.0, V, A, J) == 0.0
    assert s_curve_time(-1.0, V, A, J) == s_curve_time(1.0, V, A, J)


def _integrate(d, v, a, j, n=400_000):
    """Distance, peak speed and peak |acceleration| of the S-curve of duration s_curve_time(d),
    rebuilt from its jerk schedule (+j, 0, -j to the peak speed, then its mirror) and integrated."""
    T = s_curve_time(d, v, a, j)
    ta = T / 2  # one ramp, the cruise (if any) excluded below
    cruise = 0.0
    if T > 2 * (v / a + a / j) + 1e-12 and d > v * (v / a + a / j):  # full ramps and a cruise
        ta = v / a + a / j
        cruise = T - 2 * ta
    # the ramp's peak speed from its duration: with a plateau ta = vp / a + a / j, else ta = 2 sqrt(vp / j)
    vp = a * (ta - a / j) if ta >= 2 * a / j else j * (ta / 2) ** 2
    tj = min(a / j, ta / 2)  # jerk phase
    ramp = [(j, tj), (0.0, ta - 2 * tj), (-j, tj)]
    phases = ramp + [(0.0, cruise)] + [(-jj, dur) for jj, dur in ramp]
    dt = T / n
    t_edges = np.cumsum([dur for _, dur in phases])
    jerk = np.array([jj for jj, _ in phases])[np.minimum(np.searchsorted(t_edges, (np.arange(n) + 0.5) * dt),
                                                          len(phases) - 1)]
    # exact steps of a piecewise-constant jerk, as cumulative sums
    acc = np.concatenate([[0.0], np.cumsum(jerk * dt)])
    dv = acc[:-1] * dt + 0.5 * jerk * dt * dt
    vel = np.concatenate([[0.0], np.cumsum(dv)])
    x = float(np.sum(vel[:-1] * dt + 0.5 * acc[:-1] * dt * dt + jerk * dt ** 3 / 6))
    peak_v, peak_a, vel = float(vel.max()), float(np.abs(acc).max()), float(vel[-1])
    return x, peak_v, peak_a, vp, vel


@pytest.mark.parametrize("d", [0.01, 0.08, 0.6, 2.0])
def test_s_curve_is_feasible_and_tight(d):
    # the profile of the bound's duration covers exactly the distance within the limits and ends at
    # rest: the bound is achieved (tight) by a feasible motion; 0.01 rad never reaches amax
    x, pv, pa, vp, v_end = _integrate(d, V, A, J)
    assert pv <= V * (1 + 1e-4) and pa <= A * (1 + 1e-4)  # the integration grid's error
    assert pv == pytest.approx(vp, rel=1e-3)
    assert x == pytest.approx(d, rel=1e-4)
    assert abs(v_end) < 1e-6 * V


def test_s_curve_monotone():
    ds = np.linspace(0.0, 5.0, 200)
    ts = np.array([s_curve_time(x, V, A, J) for x in ds])
    assert np.all(np.diff(ts) > 0)


@pytest.fixture(scope="module")
def robot():
    return jm.load_robot("franka_panda")


def _retimed_line(robot, q0, q1, T=32):
    q = tr.hold_ends(np.linspace(q0, q1, T).astype(np.float32), timing="trapezoid")
    r = float(tr.interpolated_limit_ratio(q, 1.0, 0.025, 400, robot.velocity_limit, robot.acceleration_limit,
                                          robot.jerk_limit))
    return np.asarray(q), r * 1.0001


def test_anatomy_of_retimed_lines(robot):
    rng = np.random.default_rng(0)
    lo, hi = np.asarray(robot.lower), np.asarray(robot.upper)
    items = []
    for _ in range(6):
        q0, q1 = rng.uniform(lo, hi), rng.uniform(lo, hi)
        q, dt = _retimed_line(robot, q0, q1)
        a = anatomy(q, dt, robot)
        items.append(a)
        assert a["motion_time"] == pytest.approx(float(tr.moving_duration(q, dt)), rel=1e-6)
        # no trajectory within the limits beats the endpoint bound; a straight path's bound is it
        assert a["motion_time"] >= a["endpoint_bound"] * 0.999
        assert a["path_bound"] == pytest.approx(a["endpoint_bound"], rel=1e-3)
        assert 0.0 < a["velocity_use"] <= 1.0 + 1e-3
        assert a["binding"] in "vaj"
        assert a["endpoint_bound"] == pytest.approx(endpoint_bound(q[0], q[-1], robot))
    s = summary(items)
    assert s["over_path"] >= 1.0 - 1e-3
    assert sum(int(x[1:]) for x in s["binding"].split()) == len(items)
    assert np.isnan(summary([])["path_bound"])
