"""The report's interaction-control experiments 13-20 over DDS with the launch-free harness:
compliance (13, 14), impedance (15a/b), admittance as two nodes (16a/b: rpp_admittance's
compliant frame tracked by rpp_controller's impedance law), force control with an inner
position loop (17 P, 18 PI) and parallel force/position control (19 P, 20 PI).

Every expectation is computed here from shared/reference/control-laws.md
("Interaction control") with the scenario's own parameters (read from its YAML, the laws'
defaults where it gives none), never copied from a run:

* rest points: along the wall normal the closed forms of control-laws.md (compliance and
  impedance K_P (x_d - x) = h_e; admittance with K_Pt and the inner K_P in series; force and
  parallel P and PI), the free axes at x_d (force law: at x_r = FK(q0)); the contact force
  both as published on /rpp/contact_wrench and as K (x - x_w) from the end-effector position
  FK(q) of /joint_states (RppModel, independent of the controller);
* transients: along the normal each resolved-acceleration law (impedance, admittance's inner
  loop, force, parallel) with the exact model makes the end effector obey the law's own 1-D
  closed loop (M_d xdd + K_D xd + K_P x = ...; the admittance adds M_t zdd + K_Dt zd + K_Pt z
  = h_e), so :func:`_normal_axis_model` integrates that closed loop with the simulator's step
  scheme (semi-implicit Euler, the force of the state, the torque held over the step) from
  the scenario's start: it predicts the whole normal-axis trajectory, hence the largest
  penetration and the admittance half-way times. Compliance (tau = g + J^T (K_P x~ - K_D xdot))
  is not decoupled: there the prediction starts at first contact from the measured impact
  velocity, with the apparent mass along the normal 1 / (n^T B_A^-1 n) of that configuration;
* penetration bound, for every run: p_max <= p_rest + (1 + eps) max(p_1D - p_rest, 0) + 1e-7 m,
  p_rest the steady-state formula's, p_1D the 1-D model's largest penetration (its transient),
  eps = 1 % for the decoupled laws (the 1-D map is exact where theta1 stays 0 and within 1e-4
  of the penetration otherwise: joint-space Euler vs task-space Euler), 10 % for compliance
  (the 1-D model ignores the coupling with theta1 and the configuration dependence of B_A).
  The same margin bounds it from below, so the bound is the predicted transient, not a
  generous ceiling. (Rest penetration times the force trace's first-peak overshoot would be
  circular: h_e = K p of the same state, so it only restates the peak.)

Runs are shared between tests through a module-scoped cache, as in test_experiments_joint.py;
every run is lockstep, so it is deterministic whichever test makes it. The admittance runs (16a,
16b and their variants: every scenario naming rpp_admittance) run each node as its own process,
as the issue asks ("over DDS, nodes as processes for at least the admittance runs"); the others
share one executor. Durations: 16a and 16b
were raised to 12 s and 11 s (from 8 s) so that the admittance balances hold to 1e-3 at the
end (their x axis decays as exp(-K_Dt t / (2 M_t)) = exp(-t)).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import pytest
from scipy.optimize import brentq

from rpp_control.admittance import AdmittanceGains
from rpp_control.results import RunResult
from rpp_control.laws import LAWS
from rpp_control.scenario import Scenario
from rpp_msgs_py import topics
from rpp_msgs_py.bag_reader import read_bag
from rpp_sim.model import RppModel
from rpp_sim.simulator import Wall

MODEL = RppModel()
AXES = ("x", "y", "z")
POS_TOL = 1e-4           # m: rest positions (normal and free axes)
FORCE_REL = 1e-3         # relative: rest forces and the admittance balances
PI_REL = 1e-2            # PI laws reach f_d within 1 %
P_MISS = 0.05            # P laws miss f_d by more than 5 %
EPS_DECOUPLED, EPS_COMPLIANCE, DELTA = 0.01, 0.10, 1e-7

EXPERIMENTS = ["exp13_compliance_soft_wall", "exp14_compliance_stiff_wall", "exp15a_impedance_soft_wall",
               "exp15b_impedance_stiff_wall", "exp16a_admittance_soft_wall", "exp16b_admittance_stiff_wall",
               "exp17_force_p", "exp18_force_pi", "exp19_parallel_p", "exp20_parallel_pi"]
EXP16A = "exp16a_admittance_soft_wall"


# --- runs ------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def _run_cache() -> dict:
    return {}


@pytest.fixture
def run(rpp_harness, _run_cache):
    """run(name, *overrides) -> (Scenario, RunResult), each made once per module; a scenario
    with the admittance outer loop runs with the nodes as processes."""
    def get(name: str, *overrides: str) -> tuple[Scenario, RunResult]:
        key = (name, overrides)
        if key not in _run_cache:
            scenario = Scenario.load(name).with_overrides(list(overrides))
            result = rpp_harness.run(scenario, processes="rpp_admittance" in scenario.nodes)
            assert result.status["status"] == "done", result.status
            assert len(result.q) in (result.steps, result.steps + 1)    # every state recorded
            _run_cache[key] = (scenario, result)
        return _run_cache[key]
    return get


def _unsaturated(result: RunResult) -> None:
    """The 1-D predictions assume the report's unsaturated actuators: say so if the run clipped."""
    clipped = result.status.get("saturated_steps", 0)
    assert clipped == 0, (f"{result.scenario.name}: the simulator saturated the torque in {clipped} steps; "
                          "the report's interaction experiments (and these predictions) are unsaturated")


def _vec(values) -> str:
    return "[" + ", ".join(repr(float(v)) for v in values) + "]"


def _admittance_gain(name: str, gain: str) -> np.ndarray:
    params = Scenario.load(name).node_parameters("rpp_admittance")
    return np.array(params.get(gain, getattr(AdmittanceGains(), gain)), dtype=float)


def _m_t_times_4_along_x() -> tuple[str, ...]:
    m_t = _admittance_gain(EXP16A, "m_t") * np.array([4.0, 1.0, 1.0])
    return (f"rpp_admittance.m_t={_vec(m_t)}", "duration=6.0")    # 6 s: past its first peak and half-way time


def _k_pt_doubled_along_x() -> tuple[str, ...]:
    return (f"rpp_admittance.k_pt={_vec(_admittance_gain(EXP16A, 'k_pt') * np.array([2.0, 1.0, 1.0]))}",)


def _step_in_contact(m_t_factor: float) -> tuple[str, ...]:
    """16a started at rest at its final nominal pose (inside the wall) with a constant nominal
    x_d there, the damping given as 16a's ratio zeta_t = K_Dt / (2 sqrt(M_t K_Pt)), so that
    scaling M_t scales K_Dt by sqrt(M_t) and keeps every damping ratio."""
    params = Scenario.load(EXP16A).node_parameters("rpp_admittance")
    q_final = np.array(params["reference.waypoints"], dtype=float).reshape(len(params["reference.times"]), 3)[-1]
    m_t, k_dt, k_pt = (_admittance_gain(EXP16A, g) for g in ("m_t", "k_dt", "k_pt"))
    zeta_t = k_dt / (2.0 * np.sqrt(m_t * k_pt))
    return (f"rpp_sim.q0={_vec(q_final)}", "rpp_admittance.reference.type=step",
            f"rpp_admittance.reference.q_final={_vec(q_final)}", "rpp_admittance.damping=ratio",
            f"rpp_admittance.zeta_t={_vec(zeta_t)}", f"rpp_admittance.m_t={_vec(m_t * [m_t_factor, 1.0, 1.0])}",
            "duration=3.0")


# --- what the scenario says ------------------------------------------------------------------------

@dataclass(frozen=True)
class WallSpec:
    axis: int            # index of the normal's frame-0 axis
    x_w: float
    stiffness: float
    damping: float
    sign: float          # +1: the environment fills axis > x_w ("above"); -1: below

    def penetration(self, x: np.ndarray) -> np.ndarray:
        return self.sign * (np.asarray(x)[..., self.axis] - self.x_w)

    def force(self, x_n: float, v_n: float) -> float:
        """The normal component of h_e at normal position and velocity x_n, v_n (control-laws.md:
        f = K (x - x_w), pushing only while inside)."""
        p = self.sign * (x_n - self.x_w)
        return self.sign * max(self.stiffness * p + self.damping * self.sign * v_n, 0.0) if p > 0 else 0.0


def _wall(scenario: Scenario) -> WallSpec:
    sim, default = scenario.node_parameters("rpp_sim"), Wall()
    assert sim.get("wall.enabled", default.enabled)
    return WallSpec(AXES.index(sim.get("wall.axis", default.axis)),
                    float(sim.get("wall.position", default.position)),
                    float(sim.get("wall.stiffness", default.stiffness)),
                    float(sim.get("wall.damping", default.damping)),
                    1.0 if sim.get("wall.side", default.side) == "above" else -1.0)


def _dt(scenario: Scenario) -> float:
    return float(scenario.node_parameters("rpp_sim").get("dt", 1e-3))


def _q0(scenario: Scenario) -> np.ndarray:
    return np.array(scenario.node_parameters("rpp_sim").get("q0", [0.0, 0.0, 0.0]), dtype=float)


def _law(scenario: Scenario) -> str:
    return scenario.node_parameters("rpp_controller")["controller"]


def _gains(scenario: Scenario) -> dict[str, np.ndarray]:
    """The controller law's gains: its defaults, then the scenario's ``<law>.<gain>`` values."""
    name, params = _law(scenario), scenario.node_parameters("rpp_controller")
    gains = {g.name: np.array(params.get(f"{name}.{g.name}", g.default), dtype=float) * np.ones(3)
             for g in LAWS[name].gains}
    if params.get(f"{name}.damping") == "ratio":
        gains["kd"] = 2.0 * gains["zeta"] * np.sqrt(gains["md"] * gains["kp"])
    return gains


def _outer_gains(scenario: Scenario) -> dict[str, np.ndarray]:
    """The admittance outer loop's M_t, K_Dt, K_Pt (K_Dt from zeta_t with damping: ratio)."""
    params, default = scenario.node_parameters("rpp_admittance"), AdmittanceGains()
    g = {k: np.array(params.get(k, getattr(default, k)), dtype=float) * np.ones(3) for k in ("m_t", "k_dt", "k_pt")}
    if params.get("damping") == "ratio":
        g["k_dt"] = 2.0 * np.array(params["zeta_t"], dtype=float) * np.sqrt(g["m_t"] * g["k_pt"])
    return g


def _fk(q) -> np.ndarray:
    return MODEL.ee_position(np.asarray(q, dtype=float)).copy()


def _nominal(scenario: Scenario) -> Callable[[float], tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """x_d(t), xdot_d(t), xddot_d(t) in frame 0: the controller's reference, or the admittance
    outer loop's nominal one. Built here: a step to FK(q_final), or the cubic with zero velocity
    at every waypoint (MATLAB's cubicpolytraj defaults) through the FK of joint waypoints."""
    node = "rpp_admittance" if "rpp_admittance" in scenario.nodes else "rpp_controller"
    ref = scenario.node_parameters(node)
    assert ref.get("reference.space") == "operational" and ref.get("reference.points_space") == "joint", ref
    zero = np.zeros(3)
    if ref["reference.type"] == "step":
        assert float(ref.get("reference.t_step", 0.0)) == 0.0
        x_f = _fk(ref["reference.q_final"])
        return lambda t: (x_f, zero, zero)
    assert ref["reference.type"] == "cubic", ref["reference.type"]
    times = np.array(ref["reference.times"], dtype=float)
    pts = np.array([_fk(row) for row in np.array(ref["reference.waypoints"], dtype=float).reshape(len(times), 3)])

    def sample(t: float):
        if t <= times[0]:
            return pts[0], zero, zero
        if t >= times[-1]:
            return pts[-1], zero, zero
        k = int(np.searchsorted(times, t, side="right") - 1)
        T, s, delta = times[k + 1] - times[k], (t - times[k]) / (times[k + 1] - times[k]), pts[k + 1] - pts[k]
        return pts[k] + delta * (3 * s**2 - 2 * s**3), delta * (6 * s - 6 * s**2) / T, delta * (6 - 12 * s) / T**2
    return sample


@dataclass(frozen=True)
class Rest:
    x: np.ndarray        # the predicted rest position (3,)
    force: float         # the normal component of h_e at rest
    target: float        # what the law is after along the normal: f_d (force laws), else nan


def _rest(scenario: Scenario) -> Rest:
    """The rest point of control-laws.md ("Interaction control") for this scenario."""
    wall, law, g = _wall(scenario), _law(scenario), _gains(scenario)
    n, K, x_w = wall.axis, wall.stiffness, wall.x_w
    target = float("nan")
    if law in ("compliance", "impedance"):
        x = _nominal(scenario)(1e9)[0].copy()
        if "rpp_admittance" in scenario.nodes:          # K_Pt and the inner K_P in series
            k_pt = _outer_gains(scenario)["k_pt"][n]
            k = 1.0 / (1.0 / k_pt + 1.0 / g["kp"][n])
        else:
            k = g["kp"][n]
        x[n] = (k * x[n] + K * x_w) / (k + K)
    else:
        assert law in ("force", "parallel")
        free = [a for a in range(3) if a != n]
        assert np.all(g["f_d"][free] == 0.0)
        x = _fk(_q0(scenario)) if law == "force" else _nominal(scenario)(1e9)[0].copy()   # x_r or x_d
        f_d, k_f = g["f_d"][n], g["kf"][n]
        target = float(f_d)
        if g["ki"][n] > 0.0:                            # PI: f_e = f_d exactly
            x[n] = x_w + f_d / K
        else:                                           # P: x = (x_0 + K_F f_d + K_F K x_w) / (1 + K_F K)
            x[n] = (x[n] + k_f * f_d + k_f * K * x_w) / (1.0 + k_f * K)
    force = K * (x[n] - x_w)
    assert wall.penetration(x) > 0.0                    # the rest point is in contact
    return Rest(x, float(force), target)


# --- the 1-D closed loops along the normal ----------------------------------------------------------

@dataclass
class Trajectory:
    t: np.ndarray
    x: np.ndarray        # normal position
    h: np.ndarray        # normal component of h_e
    x_t: np.ndarray | None = None     # admittance: compliant frame along the normal
    x_f: np.ndarray | None = None     # force laws: x_F along the normal


def _normal_axis_model(scenario: Scenario, steps: int) -> Trajectory:
    """The law's closed loop along the wall normal, as the simulator steps it: at each state the
    force of that state, the law's acceleration command, then v += dt a, x += dt v. Exact for a
    resolved-acceleration law with the exact model (it cancels B, n and J_A^T h_e) wherever
    the map from joints to the normal coordinate is linear (theta1 = 0), to O(dt) otherwise."""
    wall, law, g, dt = _wall(scenario), _law(scenario), _gains(scenario), _dt(scenario)
    assert law in ("impedance", "force", "parallel"), law
    n = wall.axis
    zero = np.zeros(3)
    nominal = (lambda t: (zero, zero, zero)) if law == "force" else _nominal(scenario)    # the force law has none
    md, kp, kd = g["md"][n], g["kp"][n], g["kd"][n]
    x, v = _fk(_q0(scenario))[n], 0.0
    x_r = x
    out = Trajectory(np.arange(steps) * dt, np.empty(steps), np.empty(steps), np.empty(steps), np.empty(steps))
    outer = _outer_gains(scenario) if "rpp_admittance" in scenario.nodes else None
    z = zdot = integral = 0.0
    for k in range(steps):
        t = k * dt
        h = wall.force(x, v)
        out.x[k], out.h[k] = x, h
        xd, xd_dot, xd_ddot = (a[n] for a in nominal(t))
        if law == "impedance":
            if outer is not None:        # the outer loop answers this state first: x_t, xdot_t, xddot_t
                m_t, k_dt, k_pt = outer["m_t"][n], outer["k_dt"][n], outer["k_pt"][n]
                if k > 0:                # (the first update only seeds z = zdot = 0)
                    zdot += dt * (h - k_dt * zdot - k_pt * z) / m_t
                    z += dt * zdot
                zddot = (h - k_dt * zdot - k_pt * z) / m_t
                xd, xd_dot, xd_ddot = xd - z, xd_dot - zdot, xd_ddot - zddot
                out.x_t[k] = xd
            a = xd_ddot + (kd * (xd_dot - v) + kp * (xd - x) - h) / md
        else:
            ki, f_d, k_f = g["ki"][n], g["f_d"][n], g["kf"][n]
            bound = g["integral_limit"][n] / ki if ki > 0 else np.inf
            x_f = k_f * (f_d - h) + ki * integral          # the integral up to the previous state
            if ki > 0 and k > 0:
                integral = float(np.clip(integral + dt * (f_d - h), -bound, bound))
            if law == "force":
                x_f += x_r
                out.x_f[k] = x_f
                a = (kp * (x_f - x) - kd * v) / md
            else:
                out.x_f[k] = x_f
                a = xd_ddot + (kd * (xd_dot - v) + kp * (x_f + xd - x)) / md
        v += dt * a
        x += dt * v
    return out


def _compliance_contact_model(scenario: Scenario, result: RunResult) -> tuple[float, float, float]:
    """Compliance along the normal from first contact: m_eff xdd = K_P (x_d - x) - K_D xdot - h_e,
    started from the measured state at first contact, m_eff = 1 / (n^T B_A^-1 n) there. Returns
    (largest penetration, impact velocity along the normal, m_eff)."""
    wall, g, dt = _wall(scenario), _gains(scenario), _dt(scenario)
    n = wall.axis
    x_all = _positions(result)
    k_c = int(np.argmax(wall.penetration(x_all) > 0.0))
    q, qdot = result.q[k_c], result.qdot[k_c]
    b_a = MODEL.operational_space(q, qdot)[0]
    normal = np.eye(3)[n] * wall.sign
    m_eff = 1.0 / float(normal @ np.linalg.solve(b_a, normal))
    x, v = x_all[k_c, n], float((MODEL.analytical_jacobian(q) @ qdot)[n])
    v_c = v
    x_d, kp, kd = _nominal(scenario)(1e9)[0][n], g["kp"][n], g["kd"][n]
    p_max = 0.0
    for _ in range(len(result.t) - k_c):
        p_max = max(p_max, wall.sign * (x - wall.x_w))
        a = (kp * (x_d - x) - kd * v - wall.force(x, v)) / m_eff
        v += dt * a
        x += dt * v
    return p_max, v_c, m_eff


# --- measurements -----------------------------------------------------------------------------------

def _positions(result: RunResult) -> np.ndarray:
    """End-effector positions FK(q) of /joint_states, one row per state."""
    if not hasattr(result, "_x_cache"):
        result._x_cache = np.array([MODEL.ee_position(q) for q in result.q])
    return result._x_cache


def _index(result: RunResult, stamps: np.ndarray) -> np.ndarray:
    """Rows of /joint_states with these stamps."""
    k = np.searchsorted(result.t, stamps - 1e-9)
    assert np.allclose(result.t[k], stamps, atol=1e-9)
    return k


def _contact(result: RunResult) -> tuple[np.ndarray, np.ndarray]:
    wrench = result.signals["contact_wrench"]
    assert np.allclose(wrench["t"], result.t, atol=1e-9)      # one h_e per state, in step
    return wrench["t"], wrench["force"]


def _half_way_time(t: np.ndarray, y: np.ndarray, level: float, after: float) -> float:
    """The first time after ``after`` at which y reaches ``level`` (linear interpolation)."""
    k = int(np.argmax((t > after) & (y >= level)))
    assert y[k] >= level and k > 0
    return float(t[k - 1] + (level - y[k - 1]) / (y[k] - y[k - 1]) * (t[k] - t[k - 1]))


# --- 1. rest points -----------------------------------------------------------------------------------

@pytest.mark.parametrize("name", EXPERIMENTS)
def test_rests_where_control_laws_md_says(run, name):
    scenario, result = run(name)
    wall, rest, law = _wall(scenario), _rest(scenario), _law(scenario)
    n, free = wall.axis, [a for a in range(3) if a != wall.axis]
    x = _positions(result)
    t, h = _contact(result)
    last = result.t >= result.t[-1] - 0.2
    # position: along the normal and on the free axes, over the last 0.2 s (at rest, not passing by)
    assert np.abs(x[last] - rest.x).max() < POS_TOL, (x[-1], rest.x)
    # contact force as published and as K (x - x_w) from the position; nothing off the normal
    f_wrench, f_position = h[-1, n], wall.stiffness * (x[-1, n] - wall.x_w)
    assert np.abs(h[-1, free]).max() == 0.0
    if np.isnan(rest.target) or _gains(scenario)["ki"][n] == 0.0:
        for f in (f_wrench, f_position):
            assert abs(f / rest.force - 1.0) < FORCE_REL, (f, rest.force)
    if not np.isnan(rest.target):
        if _gains(scenario)["ki"][n] > 0.0:        # PI: f_d reached
            for f in (f_wrench, f_position):
                assert abs(f / rest.target - 1.0) < PI_REL, (f, rest.target)
        else:                                      # P: missed by the predicted amount
            assert abs(rest.force / rest.target - 1.0) > P_MISS
            assert abs(f_wrench / rest.target - 1.0) > P_MISS, (f_wrench, rest.target)
    if law == "parallel":                          # x = x_d + x_F at rest, on every axis
        state = result.signals["controller_state"]
        k = _index(result, state["t"][-1:])[0]
        x_d = _nominal(scenario)(result.t[k])[0]
        assert np.abs(x_d + state["position"][-1] - x[k]).max() < 1e-5      # the PI still creeps by ~1e-6


# --- 2. the stiff wall's oscillation; penetration bounds -------------------------------------------

def test_exp14_contact_force_oscillates_with_decaying_peaks_then_settles(run):
    scenario, result = run("exp14_compliance_stiff_wall")
    rest = _rest(scenario)
    n = _wall(scenario).axis
    t, h = _contact(result)
    f = h[:, n]
    k_c = int(np.argmax(f > 0.0))
    dev, band = f[k_c:] - rest.force, FORCE_REL * rest.force
    # sign changes of f - f_final after first contact, counted outside a 1e-3 band (hysteresis:
    # the rounding noise at rest does not count), and the largest |f - f_final| between them
    sign, crossings, peaks = 0, [], []
    for i, d in enumerate(dev):
        if abs(d) > band and np.sign(d) != sign:
            if sign != 0:
                crossings.append(t[k_c + i])
                peaks.append(0.0)
            sign = np.sign(d)
        if peaks:
            peaks[-1] = max(peaks[-1], abs(d))
    assert len(crossings) >= 3, crossings
    assert all(a > b for a, b in zip(peaks, peaks[1:])), peaks        # decaying
    # (the size of the first peak: test_max_penetration_..., against the predicted transient)
    settled = t >= t[-1] - 1.0
    assert np.abs(f[settled] / rest.force - 1.0).max() < FORCE_REL


PENETRATION_RUNS = [(name, ()) for name in EXPERIMENTS] + [
    (EXP16A, _m_t_times_4_along_x()), (EXP16A, _k_pt_doubled_along_x()),
    (EXP16A, _step_in_contact(1.0)), (EXP16A, _step_in_contact(4.0))]


PENETRATION_IDS = EXPERIMENTS + ["exp16a-m_t-x4", "exp16a-k_pt-x2", "exp16a-step-in-contact",
                                 "exp16a-step-in-contact-m_t-x4"]


@pytest.mark.parametrize("name, overrides", PENETRATION_RUNS, ids=PENETRATION_IDS)
def test_max_penetration_is_the_rest_one_plus_the_predicted_transient(run, name, overrides):
    scenario, result = run(name, *overrides)
    _unsaturated(result)
    wall, rest = _wall(scenario), _rest(scenario)
    p_rest = float(wall.penetration(rest.x))
    p_max = float(wall.penetration(_positions(result)).max())
    if _law(scenario) == "compliance":
        p_model, _, _ = _compliance_contact_model(scenario, result)
        eps = EPS_COMPLIANCE
    else:
        model = _normal_axis_model(scenario, len(result.t))
        p_model, eps = float((wall.sign * (model.x - wall.x_w)).max()), EPS_DECOUPLED
    transient = max(p_model - p_rest, 0.0)
    assert p_max <= p_rest + (1.0 + eps) * transient + DELTA, (p_max, p_rest, p_model)
    assert p_max >= p_rest + (1.0 - eps) * transient - DELTA, (p_max, p_rest, p_model)


# --- 3. physical trends -----------------------------------------------------------------------------

@pytest.mark.parametrize("soft, stiff", [("exp13_compliance_soft_wall", "exp14_compliance_stiff_wall"),
                                         ("exp15a_impedance_soft_wall", "exp15b_impedance_stiff_wall"),
                                         ("exp16a_admittance_soft_wall", "exp16b_admittance_stiff_wall")])
def test_a_stiffer_wall_gives_less_penetration_and_more_force(run, soft, stiff):
    measured = {}
    for name in (soft, stiff):
        scenario, result = run(name)
        wall = _wall(scenario)
        x = _positions(result)
        measured[name] = (wall.stiffness, float(wall.penetration(x[-1])), float(_contact(result)[1][-1, wall.axis]),
                          float(wall.penetration(x).max()))
    (k_soft, p_soft, f_soft, pmax_soft), (k_stiff, p_stiff, f_stiff, pmax_stiff) = measured[soft], measured[stiff]
    assert k_stiff > k_soft
    assert 0.0 < p_stiff < p_soft and pmax_stiff < pmax_soft
    assert f_stiff > f_soft > 0.0


def _z_along_normal(scenario: Scenario, result: RunResult) -> tuple[np.ndarray, np.ndarray]:
    """z = x_d - x_t along the normal, every step, from the outer loop's published x_t."""
    n, nominal = _wall(scenario).axis, _nominal(scenario)
    frame = result.signals["cartesian_reference"]
    return frame["t"], np.array([nominal(t)[0][n] for t in frame["t"]]) - frame["x"][:, n]


def test_a_larger_m_t_makes_the_compliant_frame_slower(run):
    """16a with M_t x 4 along x (K_Dt as given, so the damping ratio halves: only the ordering is
    a law here, not the sqrt(M_t) scaling; the next test checks that). x_t's own half-way time
    from its start (0.55) to its rest value is reached before the first contact, where x_t = x_d
    whatever M_t: it cannot tell them apart. Measured instead: the time from first contact for
    the compliant displacement z = x_d - x_t to reach half its rest value h_e / K_Pt (the same
    for both), against the 1-D closed loop of outer and inner loop (:func:`_normal_axis_model`)."""
    times = {}
    for overrides in ((), _m_t_times_4_along_x()):
        scenario, result = run(EXP16A, *overrides)
        _unsaturated(result)
        wall, rest = _wall(scenario), _rest(scenario)
        z_rest = rest.force / _outer_gains(scenario)["k_pt"][wall.axis]
        t_contact = float(result.t[np.argmax(wall.penetration(_positions(result)) > 0.0)])
        t, z = _z_along_normal(scenario, result)
        measured = _half_way_time(t, z, 0.5 * z_rest, t_contact) - t_contact
        model = _normal_axis_model(scenario, len(result.t))
        nominal = np.array([_nominal(scenario)(tk)[0][wall.axis] for tk in model.t])
        t_contact_model = float(model.t[np.argmax(wall.sign * (model.x - wall.x_w) > 0.0)])
        predicted = _half_way_time(model.t, nominal - model.x_t, 0.5 * z_rest, t_contact_model) - t_contact_model
        assert abs(t_contact - t_contact_model) < 1e-9
        assert abs(measured - predicted) < 2e-3, (overrides, measured, predicted)
        times[overrides] = measured
    slow, fast = times[_m_t_times_4_along_x()], times[()]
    assert slow > fast * 1.2, (fast, slow)


def test_admittance_rise_time_scales_with_sqrt_m_t_at_a_fixed_damping_ratio(run):
    """From rest in contact with a constant nominal x_d, z obeys a second-order step response:
    with the inner loop quasi-static (its K_P in series with the wall, K_s = K K_P / (K + K_P)),
    M_t zdd + K_Dt zd + (K_Pt + K_s) z = K_s (x_d - x_w). With K_Dt = 2 zeta_t sqrt(M_t K_Pt)
    (damping: ratio) the closed loop's zeta is fixed, so the half-way time is tau(zeta) / omega_n
    and scales with sqrt(M_t): x 4 doubles it."""
    half = {}
    for factor in (1.0, 4.0):
        scenario, result = run(EXP16A, *_step_in_contact(factor))
        _unsaturated(result)
        wall, g, outer = _wall(scenario), _gains(scenario), _outer_gains(scenario)
        n, K = wall.axis, wall.stiffness
        k_s = K * g["kp"][n] / (K + g["kp"][n])
        m_t, k_dt, k_pt = outer["m_t"][n], outer["k_dt"][n], outer["k_pt"][n]
        x_d = _nominal(scenario)(0.0)[0][n]
        z_final = k_s * (x_d - wall.x_w) / (k_pt + k_s)
        omega = np.sqrt((k_pt + k_s) / m_t)
        zeta = k_dt / (2.0 * np.sqrt(m_t * (k_pt + k_s)))
        assert zeta < 1.0
        omega_d = omega * np.sqrt(1.0 - zeta**2)

        def response(t):
            return 1.0 - np.exp(-zeta * omega * t) * (np.cos(omega_d * t) + zeta / np.sqrt(1 - zeta**2)
                                                      * np.sin(omega_d * t))
        predicted = brentq(lambda t: response(t) - 0.5, 0.0, np.pi / omega_d)
        t, z = _z_along_normal(scenario, result)
        measured = _half_way_time(t, z, 0.5 * z_final, -1.0)
        assert abs(measured / predicted - 1.0) < 0.01, (factor, measured, predicted)
        half[factor] = (measured, predicted, zeta)
    assert half[1.0][2] == pytest.approx(half[4.0][2], rel=1e-12)      # the same damping ratio
    assert half[4.0][0] / half[1.0][0] == pytest.approx(np.sqrt(4.0), rel=0.01)


def test_a_higher_k_pt_gives_more_force_the_series_spring_prediction(run):
    (s_base, r_base), (s_stiff, r_stiff) = run(EXP16A), run(EXP16A, *_k_pt_doubled_along_x())
    n = _wall(s_base).axis
    assert _outer_gains(s_stiff)["k_pt"][n] == 2.0 * _outer_gains(s_base)["k_pt"][n]
    f_base, f_stiff = _contact(r_base)[1][-1, n], _contact(r_stiff)[1][-1, n]
    rest = _rest(s_stiff)                       # 1/K_eff = 1/K_Pt + 1/K_P with the doubled K_Pt
    assert f_stiff > f_base * 1.3
    assert abs(f_stiff / rest.force - 1.0) < FORCE_REL, (f_stiff, rest.force)
    assert abs(_positions(r_stiff)[-1, n] - rest.x[n]) < POS_TOL


# --- 4. the admittance balances at rest --------------------------------------------------------------

@pytest.mark.parametrize("name, overrides", [("exp16a_admittance_soft_wall", ()),
                                             ("exp16b_admittance_stiff_wall", ()),
                                             (EXP16A, _k_pt_doubled_along_x())],
                         ids=["exp16a", "exp16b", "exp16a-k_pt-x2"])
def test_admittance_frames_balance_the_contact_force_at_rest(run, name, overrides):
    scenario, result = run(name, *overrides)
    wall, g, outer = _wall(scenario), _gains(scenario), _outer_gains(scenario)
    n, free = wall.axis, [a for a in range(3) if a != wall.axis]
    x_d = _nominal(scenario)(1e9)[0]             # the final nominal FK of the last waypoint
    t, h = _contact(result)
    h_e = h[-1, n]
    tol = FORCE_REL * _rest(scenario).force
    frame = result.signals["cartesian_reference"]
    assert np.allclose(frame["t"], result.t, atol=1e-9)       # one compliant frame per state
    x_t = frame["x"][-1]
    assert abs(outer["k_pt"][n] * (x_d[n] - x_t[n]) - h_e) < tol, (x_t, h_e)
    assert np.abs(x_t[free] - x_d[free]).max() < POS_TOL
    # the outer loop's state z = x_d - x_t (100 Hz) at rest: h_e / K_Pt
    state = result.signals["admittance_state"]
    k = _index(result, state["t"][-1:])[0]
    assert abs(outer["k_pt"][n] * state["position"][-1, n] - h[k, n]) < tol
    assert np.abs(state["position"][-1, free]).max() < 1e-12
    # the inner impedance law's balance K_P (x_t - x_e) = h_e
    x_e = _positions(result)[-1]
    assert abs(g["kp"][n] * (x_t[n] - x_e[n]) - h_e) < tol, (x_t[n] - x_e[n], h_e / g["kp"][n])
    assert np.abs(x_t[free] - x_e[free]).max() < 1e-6


# --- 5. the force laws' x_F --------------------------------------------------------------------------

def _x_f_names(result: RunResult) -> list[str]:
    (_, first), *_ = read_bag(result.bag, [topics.CONTROLLER_STATE])[topics.CONTROLLER_STATE]
    return list(first.name)


def _x_f_ceiling(scenario: Scenario) -> float:
    """x_r + K_F f_d + integral_limit along the normal: with f_e >= 0 pushing, K_F (f_d - f_e)
    <= K_F f_d, and the clamp keeps K_I integral <= integral_limit (the law's default unless
    the scenario sets it)."""
    g, n = _gains(scenario), _wall(scenario).axis
    return float(_fk(_q0(scenario))[n] + g["kf"][n] * g["f_d"][n] + g["integral_limit"][n])


@pytest.mark.parametrize("name", ["exp17_force_p", "exp18_force_pi"])
def test_force_law_x_f_is_reached_at_rest_and_bounded_by_the_clamp(run, name):
    scenario, result = run(name)
    assert _x_f_names(result) == ["x_F.x", "x_F.y", "x_F.z"]
    state = result.signals["controller_state"]
    k = _index(result, state["t"])
    x, rest = _positions(result), _rest(scenario)
    assert np.abs(state["position"][-1] - x[k[-1]]).max() < 1e-6         # the inner loop reaches x_F
    assert np.abs(state["position"][-1] - rest.x).max() < POS_TOL
    # the published x_F is the law's, as the 1-D force loop predicts it at those states
    _unsaturated(result)
    model = _normal_axis_model(scenario, len(result.t))
    n = _wall(scenario).axis
    assert np.abs(state["position"][:, n] - model.x_f[k]).max() < 1e-9
    if _gains(scenario)["ki"][n] > 0.0:
        ceiling = _x_f_ceiling(scenario)
        assert state["position"][:, n].max() <= ceiling + 1e-12
        assert model.x_f.max() <= ceiling + 1e-12


def test_force_pi_anti_windup_clamp_binds_without_a_wall(run):
    """Experiment 18 with no contact: f_e = 0, the integral grows until K_I integral reaches
    integral_limit at t = limit / (K_I f_d), then x_F stays at x_r + K_F f_d + limit exactly
    (the arm meanwhile rests at the d3 stop). In experiment 18 itself the clamp never binds."""
    scenario, result = run("exp18_force_pi", "rpp_sim.wall.enabled=false", "duration=1.0")
    original = Scenario.load("exp18_force_pi")
    g, n = _gains(original), _wall(original).axis
    ceiling = _x_f_ceiling(original)
    state = result.signals["controller_state"]
    x_f = state["position"][:, n]
    assert x_f.max() <= ceiling + 1e-12
    assert abs(x_f[-1] - ceiling) < 1e-12
    t_bind = g["integral_limit"][n] / (g["ki"][n] * g["f_d"][n])
    first = float(state["t"][np.argmax(x_f >= ceiling - 1e-12)])
    assert t_bind <= first < t_bind + 0.011                                 # the next 100 Hz sample
    x_r = _fk(_q0(scenario))
    free = [a for a in range(3) if a != n]
    assert np.abs(state["position"][:, free] - x_r[free]).max() < 1e-12     # free axes hold x_r
