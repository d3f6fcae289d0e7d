"""Where an interaction run comes to rest against the wall, by the analytic balances of
``reference/control-laws.md`` (report 5.5-5.9), so that ``rpp run`` can print the rest
position and contact force next to their prediction.

Along the wall normal (frame-0 axis i, wall at x_w, stiffness K) the contact force is
h_i = K (x - x_w) whichever side the environment is on, and at rest:

- compliance, impedance: K_P (x_d - x) = h_i, so x = (K_P x_d + K x_w) / (K_P + K);
- admittance (outer K_Pt in series with the inner K_P): the same with 1/K_eff = 1/K_Pt + 1/K_P;
- force control, P: x = x_r + K_F (f_d - h_i); PI: h_i = f_d, x = x_w + f_d / K;
- parallel force/position: as force control with x_d in place of x_r.

A prediction that leaves the end effector on the free side of the wall means no contact:
then it rests where its reference (and, for force laws, K_F f_d) puts it, with no force.
A PI law that cannot reach h_i = f_d (no contact, or the anti-windup clamp too tight) rests
as the P law does with its integral term at the clamp, K_I integral = +-integral_limit: the
force error keeps one sign, so the integral winds up to the limit (control-laws.md, 5.8).
:func:`predict_rest` is pure numpy; :func:`predict_run` reads a scenario through the
nodes' own parameter specs (and so imports them).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

AXES = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True)
class RestPrediction:
    """The predicted rest along the wall normal: position (m, frame 0) and force (N)."""

    law: str
    axis: str
    position: float
    force: float


def _axis_gain(values: Mapping[str, Any], key: str, i: int) -> float:
    v = np.asarray(values[key], dtype=float).reshape(-1)
    return float(v[0] if v.size == 1 else v[i])


def predict_run(scenario: Any, duration: float) -> RestPrediction | None:
    """The prediction for a scenario's run (:class:`~rpp_control.scenario.Scenario`), with
    every value the nodes would use (their defaults and the scenario's): None without a wall
    or an interaction law."""
    from .admittance_node import parameter_specs as admittance_specs
    from .controller_node import controller_config, controller_model, parameter_specs, reference_generator
    from .trajectory import in_space
    from rpp_sim.sim_node import parameter_specs as sim_specs

    def values(specs: Any, node: str) -> dict[str, Any]:
        given = scenario.node_parameters(node)
        return {s.name: s.coerce(given.get(s.name, s.default)) for s in specs}

    sim, ctrl = values(sim_specs(), "rpp_sim"), values(parameter_specs(), "rpp_controller")
    if not sim["wall.enabled"] or ctrl["robot"] != "rpp":
        return None
    model = controller_model(ctrl)
    cfg = controller_config(ctrl, model)
    gains = {g.name: ctrl[f"{cfg.law.name}.{g.name}"] for g in cfg.law.gains}
    gains.update(cfg.gains)
    wall = {key: sim[f"wall.{key}"] for key in ("axis", "position", "side", "stiffness")}
    x_r = model.ee_position(np.asarray(sim["q0"] or np.zeros(3), dtype=float))
    k_pt = None
    source = cfg.reference
    if "rpp_admittance" in scenario.nodes:
        outer = values(admittance_specs(), "rpp_admittance")
        k_pt = _axis_gain(outer, "k_pt", AXES[wall["axis"]])
        source = reference_generator(outer, model)
    if source is None:
        return None
    x_d = in_space(model, source.sample(duration), "operational").x  # type: ignore[union-attr]
    return predict_rest(cfg.law.name, gains, wall=wall, x_d=np.asarray(x_d), x_r=x_r, k_pt=k_pt)


def predict_rest(law: str, gains: Mapping[str, Any], *, wall: Mapping[str, Any], x_d: np.ndarray,
                 x_r: np.ndarray | None = None, k_pt: float | None = None) -> RestPrediction | None:
    """The rest of ``law`` with ``gains`` (per axis, as its parameters) against ``wall``
    (``axis``, ``position``, ``side``, ``stiffness``), nominal target ``x_d`` (frame 0),
    switch-in position ``x_r`` (force control) and outer stiffness ``k_pt`` along the
    normal (admittance). None for a law without a balance against the wall."""
    i, x_w, k = AXES[wall["axis"]], float(wall["position"]), float(wall["stiffness"])
    outside = 1.0 if wall["side"] == "above" else -1.0       # the side the environment fills

    def rest(free: float, contact: float) -> RestPrediction:
        if k <= 0 or outside * (contact - x_w) <= 0:          # never reaches into the wall
            return RestPrediction(law, wall["axis"], free, 0.0)
        return RestPrediction(law, wall["axis"], contact, k * (contact - x_w))

    if law in ("compliance", "impedance"):
        k_p = _axis_gain(gains, "kp", i)
        if k_pt is not None:                                    # the admittance outer loop in series
            k_p = 1.0 / (1.0 / k_pt + 1.0 / k_p)
        return rest(float(x_d[i]), (k_p * x_d[i] + k * x_w) / (k_p + k))
    if law in ("force", "parallel"):
        base = float((x_r if law == "force" else x_d)[i])  # type: ignore[index]
        k_f, k_i, f_d = (_axis_gain(gains, key, i) for key in ("kf", "ki", "f_d"))
        if k_i > 0:
            limit = _axis_gain(gains, "integral_limit", i)
            # f_e = f_d is reachable: f_d pushes into the environment (or is 0 with the base inside it)
            if k > 0 and (outside * f_d > 0 or (f_d == 0 and outside * (base - x_w) > 0)):
                needed = x_w + f_d / k - base            # the K_I integral at x = x_w + f_d / K (f_e = f_d)
                if abs(needed) <= limit:
                    return RestPrediction(law, wall["axis"], x_w + f_d / k, f_d)
                base += float(np.clip(needed, -limit, limit))   # clamped: the P law on the shifted base
            else:
                base += float(np.sign(f_d)) * limit      # f_e never reaches f_d: wound up to the clamp
        return rest(base + k_f * f_d, (base + k_f * f_d + k_f * k * x_w) / (1.0 + k_f * k))
    return None
