"""The rest point of an interaction run next to its prediction (issue 9, "Beyond"):
:func:`rpp_control.rest_points.predict_rest` for every interaction law, both wall sides and
the no-contact branch; :func:`~rpp_control.rest_points.predict_run` for the built-in
interaction scenarios; and what ``rpp run`` prints of it (``--json`` and the text line).

The expectations are not the module's closed forms: each comes from the balance of
shared/reference/control-laws.md ("Interaction control") solved numerically against the
piecewise wall force h(x) = K max(s (x - x_w), 0) s (s = +1 for an environment above x_w,
-1 below): brentq on the monotonic balance, and for the PI laws the force loop's integral
stepped quasi-statically (x at the P balance for the integral so far, the integral growing
by K_I (f_d - h(x)) dt, clamped to |K_I integral| <= integral_limit) until it stops moving.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.optimize import brentq

from rpp_control.rest_points import AXES, RestPrediction, predict_rest, predict_run
from rpp_control.scenario import Scenario
from rpp_msgs_py import topics
from rpp_msgs_py.bag_reader import read_bag
from rpp_sim.model import RppModel
from test_experiments_interaction import EXPERIMENTS, _nominal, _rest, _wall

MODEL = RppModel()
EXP13 = "exp13_compliance_soft_wall"


def _h(x: float, x_w: float, k: float, s: float) -> float:
    """The normal component of h_e at x: K (x - x_w) inside the environment, 0 outside."""
    return s * k * max(s * (x - x_w), 0.0)


def _balance(residual, centre: float) -> float:
    """The root of a decreasing residual(x) (the laws' balances are), bracketed around ``centre``."""
    return float(brentq(residual, centre - 10.0, centre + 10.0, xtol=1e-15, rtol=1e-15))


def _expected(law: str, gains: dict, wall: dict, x_d: np.ndarray, x_r: np.ndarray | None,
              k_pt: float | None) -> tuple[float, float]:
    """(position, force) along the normal at rest, from the balances (module docstring)."""
    i, x_w, k = AXES[wall["axis"]], wall["position"], wall["stiffness"]
    s = 1.0 if wall["side"] == "above" else -1.0

    def h(x: float) -> float:
        return _h(x, x_w, k, s)

    if law in ("compliance", "impedance"):
        k_p = gains["kp"][i] if k_pt is None else 1.0 / (1.0 / k_pt + 1.0 / gains["kp"][i])
        x = _balance(lambda x: k_p * (x_d[i] - x) - h(x), x_d[i])         # K_P (x_d - x) = h_e
        return x, h(x)
    base = (x_r if law == "force" else x_d)[i]
    k_f, k_i, f_d = gains["kf"][i], gains["ki"][i], gains["f_d"][i]

    def p_rest(offset: float) -> float:                                  # x = base + offset + K_F (f_d - h(x))
        return _balance(lambda x: base + offset + k_f * (f_d - h(x)) - x, base)

    if k_i == 0.0:
        x = p_rest(0.0)
        return x, h(x)
    limit, offset = gains["integral_limit"][i], 0.0
    gain = k_i * max(k / (1.0 + k_f * k), 1e-3)
    dt = 0.5 / gain                                                     # the quasi-static loop's step
    for _ in range(10_000):                    # in contact the error halves each step; free, it winds up
        x = p_rest(offset)
        grown = float(np.clip(offset + dt * k_i * (f_d - h(x)), -limit, limit))
        offset, change = grown, abs(grown - offset)
        if change < 1e-13:
            break
    else:
        raise AssertionError("the PI force loop did not settle")
    x = p_rest(offset)
    return x, h(x)


def _gains(kp=300.0, kf=0.0, ki=0.0, f_d=0.0, integral_limit=0.25) -> dict[str, list[float]]:
    """Per-axis gains, the given value on every axis (only the normal's matters)."""
    return {"kp": [kp] * 3, "kf": [kf] * 3, "ki": [ki] * 3, "f_d": [f_d] * 3, "integral_limit": [integral_limit] * 3}


#: (id, law, gains, k_pt, contact): a reference reaching in by `depth` (its sign: into the environment
#: for `contact`, away from it otherwise), the force laws' f_d pushing in (or away) along the normal.
LAWS = [
    ("compliance", "compliance", dict(kp=50.0), None),
    ("impedance", "impedance", dict(kp=300.0), None),
    ("admittance", "impedance", dict(kp=1000.0), 1.0),
    ("force-p", "force", dict(kf=10.0, f_d=0.07), None),
    ("force-pi", "force", dict(kf=10.0, ki=15.0, f_d=0.07), None),
    ("parallel-p", "parallel", dict(kf=4.0, f_d=0.1), None),
    ("parallel-pi", "parallel", dict(kf=4.0, ki=2.0, f_d=0.1), None),
]
#: The wall per side: x at 0.6 above (the report's), z at 0.3 below (the arm pushing down through d2).
WALLS = {"above": {"axis": "x", "position": 0.6, "side": "above", "stiffness": 5.0},
         "below": {"axis": "z", "position": 0.3, "side": "below", "stiffness": 200.0}}


def _case(law: str, spec: dict, side: str, contact: bool) -> tuple[dict, dict, np.ndarray, np.ndarray]:
    """(gains, wall, x_d, x_r): the reference 4.7 cm beyond the wall (contact) or 3 cm short of it;
    a force law's f_d pushing into the environment, the force law's x_r 5 cm short of the wall."""
    wall = WALLS[side]
    i, s = AXES[wall["axis"]], 1.0 if side == "above" else -1.0
    x_d, x_r = np.array([0.55, 0.02, 0.36]), np.array([0.55, 0.02, 0.36])
    x_d[i] = wall["position"] + s * (0.047 if contact else -0.03)
    x_r[i] = wall["position"] - s * 0.05
    given = dict(spec)
    if "f_d" in given:
        given["f_d"] = s * given["f_d"] * (1.0 if contact else -1.0)        # away from the wall: no contact
    return _gains(**given), wall, x_d, x_r


@pytest.mark.parametrize("contact", [True, False], ids=["contact", "no-contact"])
@pytest.mark.parametrize("side", ["above", "below"])
@pytest.mark.parametrize("name, law, spec, k_pt", LAWS, ids=[c[0] for c in LAWS])
def test_predict_rest_is_the_balance_of_each_law_on_either_side(name, law, spec, k_pt, side, contact):
    gains, wall, x_d, x_r = _case(law, spec, side, contact)
    got = predict_rest(law, gains, wall=wall, x_d=x_d, x_r=x_r, k_pt=k_pt)
    x, f = _expected(law, gains, wall, x_d, x_r, k_pt)
    assert isinstance(got, RestPrediction) and (got.law, got.axis) == (law, wall["axis"])
    assert got.position == pytest.approx(x, abs=1e-10) and got.force == pytest.approx(f, abs=1e-10)
    s = 1.0 if side == "above" else -1.0
    if contact:
        assert s * got.force > 1e-3 and s * (got.position - wall["position"]) > 0       # pushing into it
        if "ki" in spec:                                                               # PI: f_e = f_d
            assert got.force == pytest.approx(gains["f_d"][0], rel=1e-12)
    else:
        assert got.force == 0.0 and s * (got.position - wall["position"]) < 0          # resting short of it


@pytest.mark.parametrize("law, kf, ki", [("force", 10.0, 15.0), ("parallel", 4.0, 2.0)])
def test_a_pi_law_whose_clamp_is_too_tight_rests_as_the_p_law_at_the_clamp(law, kf, ki):
    """f_d = 0.07 N pushing into the wall, but |K_I integral| <= 0.01 m cannot bring the end
    effector far enough in for f_e = f_d: the integral winds up to the clamp and the law rests
    at the P balance on base + 0.01 m, short of f_d; without a wall in reach (f_d pulling away)
    the integral winds up the other way, to base - 0.01 m + K_F f_d."""
    wall = WALLS["above"]
    x_d, x_r = np.array([0.52, 0.0, 0.36]), np.array([0.52, 0.0, 0.36])
    gains = _gains(kf=kf, ki=ki, f_d=0.07, integral_limit=0.01)
    got = predict_rest(law, gains, wall=wall, x_d=x_d, x_r=x_r)
    x, f = _expected(law, gains, wall, x_d, x_r, None)
    assert got.position == pytest.approx(x, abs=1e-10) and got.force == pytest.approx(f, abs=1e-10)
    assert 0.0 < got.force < 0.07 * 0.95
    assert got.position == pytest.approx((0.53 + kf * 0.07 + kf * 5.0 * 0.6) / (1.0 + kf * 5.0), abs=1e-12)
    away = _gains(kf=kf, ki=ki, f_d=-0.07, integral_limit=0.01)
    free = predict_rest(law, away, wall=wall, x_d=x_d, x_r=x_r)
    assert (free.position, free.force) == (pytest.approx(0.52 - 0.01 - kf * 0.07, abs=1e-12), 0.0)
    assert free.position == pytest.approx(_expected(law, away, wall, x_d, x_r, None)[0], abs=1e-10)


def test_predict_rest_without_a_balance_or_a_wall_spring():
    wall = WALLS["above"]
    x_d = np.array([0.65, 0.0, 0.36])
    assert predict_rest("joint_pd", {"kp": [1.0] * 3}, wall=wall, x_d=x_d) is None
    assert predict_rest("operational_pd", {"kp": [1.0] * 3}, wall=wall, x_d=x_d) is None
    soft = predict_rest("compliance", _gains(kp=50.0), wall={**wall, "stiffness": 0.0}, x_d=x_d)
    assert (soft.position, soft.force) == (0.65, 0.0)                  # K = 0: nothing pushes back


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_predict_run_of_each_interaction_scenario_is_the_tests_own_rest(name):
    """predict_run reads the scenario through the nodes' specs (defaults included): its rest
    along the normal is test_experiments_interaction's independent one, to 1e-12."""
    scenario = Scenario.load(name)
    got = predict_run(scenario, scenario.duration)
    rest, wall = _rest(scenario), _wall(scenario)
    assert got is not None and got.axis == "xyz"[wall.axis]
    assert got.position == pytest.approx(rest.x[wall.axis], abs=1e-12)
    assert got.force == pytest.approx(rest.force, abs=1e-12)
    assert predict_run(scenario.with_overrides(["rpp_sim.wall.enabled=false"]), scenario.duration) is None


def _json_after_banner(out: str) -> dict:
    return json.loads(out[out.index("\n{") + 1:])            # after the 'running ...' line


def test_rpp_run_prints_the_rest_next_to_the_prediction(tmp_path, capsys):
    """``rpp run exp13 --json``: the rest fields are the last state's FK and contact force from
    the bag, and the prediction is (K_P x_d + K x_w) / (K_P + K), K (x - x_w) from the YAML;
    the run has come to rest there (1e-4 m, 1e-3 of the force). The text summary prints the
    same prediction (a short run: the prediction does not depend on the duration)."""
    from rpp_control.cli import main

    bag = tmp_path / "exp13.mcap"
    assert main(["run", EXP13, "--in-process", "--json", "--bag", str(bag)]) == 0
    rest = _json_after_banner(capsys.readouterr().out)["rest"]
    scenario = Scenario.load(EXP13)
    sim, ctrl = scenario.node_parameters("rpp_sim"), scenario.node_parameters("rpp_controller")
    k, x_w, k_p = sim["wall.stiffness"], sim["wall.position"], ctrl["compliance.kp"][0]
    x_d = MODEL.ee_position(np.array(ctrl["reference.q_final"], dtype=float))[0]
    predicted = (k_p * x_d + k * x_w) / (k_p + k)
    assert (rest["law"], rest["axis"]) == ("compliance", "x")
    assert rest["predicted_position"] == pytest.approx(predicted, abs=1e-12)
    assert rest["predicted_force"] == pytest.approx(k * (predicted - x_w), abs=1e-12)
    assert predicted == pytest.approx(0.642502, abs=1e-6)                # the report's number
    messages = read_bag(bag, [topics.JOINT_STATES, topics.CONTACT_WRENCH])
    (_, state), (_, wrench) = messages[topics.JOINT_STATES][-1], messages[topics.CONTACT_WRENCH][-1]
    assert rest["position"] == MODEL.ee_position(np.array(state.position))[0]
    assert rest["force"] == wrench.wrench.force.x
    assert abs(rest["position"] - predicted) < 1e-4
    assert abs(rest["force"] / rest["predicted_force"] - 1.0) < 1e-3

    assert main(["run", EXP13, "--in-process", "--duration", "0.3", "--bag", str(tmp_path / "short.mcap")]) == 0
    out = capsys.readouterr().out
    line = next(row for row in out.splitlines() if row.startswith("rest along x"))
    assert f"predicted {predicted:.6f} m, {k * (predicted - x_w):.5g} N (compliance)" in line, line


def test_the_admittance_prediction_uses_the_outer_nominal_and_k_pt_in_series():
    """exp16a: x_d is rpp_admittance's nominal at the run's end, K_Pt = 1 in series with the
    inner K_P = 1000 (control-laws.md: x = 0.608326, f = 0.04163 N)."""
    scenario = Scenario.load("exp16a_admittance_soft_wall")
    got = predict_run(scenario, scenario.duration)
    x_d = _nominal(scenario)(scenario.duration)[0][0]
    k_eff = 1.0 / (1.0 / 1.0 + 1.0 / 1000.0)
    assert got.position == pytest.approx((k_eff * x_d + 5.0 * 0.6) / (k_eff + 5.0), abs=1e-12)
    assert (round(got.position, 6), round(got.force, 5)) == (0.608326, 0.04163)
