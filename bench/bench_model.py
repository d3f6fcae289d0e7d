"""Cost per call of RppModel's functions, next to the raw Pinocchio call each wraps
and the numpy re-derivation (rpp_sim.derivation) of the same quantity.

Median over repeats of timeit, in microseconds per call, at one random state
inside the joint limits. Run: ``python bench/bench_model.py`` (a few seconds).
"""

from __future__ import annotations

import sys
import timeit
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pinocchio as pin

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from rpp_sim import derivation as d  # noqa: E402
from rpp_sim.model import RppModel  # noqa: E402

REPEATS = 7
TARGET_SECONDS = 0.02  # per repeat


def cost_us(f: Callable[[], object]) -> float:
    """Median cost of one call of f in microseconds."""
    number = max(1, int(TARGET_SECONDS / max(timeit.timeit(f, number=1), 1e-7)))
    times = timeit.repeat(f, number=number, repeat=REPEATS)
    return float(np.median(times)) / number * 1e6


def main() -> int:
    model = RppModel.from_yaml()
    p, pm, pd = model.params, model.model, model.model.createData()
    rng = np.random.default_rng(0)
    q = rng.uniform(model.q_min, model.q_max)
    qd, qdd = rng.normal(size=3), rng.normal(size=3)
    tau = model.inverse_dynamics(q, qd, qdd)
    g0 = d.gravity_vector_0(p)
    ee = model.frame_ids["ee"]
    p_0e = model.ee_position(q)

    def pin_fk() -> None:
        pin.framesForwardKinematics(pm, pd, q)

    def pin_jacobian() -> None:
        pin.computeJointJacobians(pm, pd, q)
        pin.updateFramePlacements(pm, pd)
        pin.getFrameJacobian(pm, pd, ee, pin.LOCAL_WORLD_ALIGNED)

    def pin_jacobian_dot() -> None:
        pin.computeJointJacobiansTimeVariation(pm, pd, q, qd)
        pin.updateFramePlacements(pm, pd)
        pin.getFrameJacobianTimeVariation(pm, pd, ee, pin.LOCAL_WORLD_ALIGNED)

    # (name, RppModel call, raw Pinocchio call, numpy re-derivation); None where there is none.
    # The numpy column of nonlinear_effects/inverse_dynamics is NE (section 4.4), of
    # forward_dynamics a solve of B qdd = tau - NE(q, qd, 0, g0).
    Call = Callable[[], object] | None
    rows: list[tuple[str, Call, Call, Call]] = [
        ("fk (H_e^0)", lambda: model.fk(q, "0"), pin_fk, lambda: d.dh_fk(p, q).H_e0),
        ("ik", lambda: model.ik(p_0e), None, None),
        ("geometric_jacobian (0)", lambda: model.geometric_jacobian(q, "0"), pin_jacobian,
         lambda: d.report_J_0(p, q)),
        ("analytical_jacobian_dot", lambda: model.analytical_jacobian_dot(q, qd), pin_jacobian_dot, None),
        ("inertia B", lambda: model.inertia(q), lambda: pin.crba(pm, pd, q), lambda: d.inertia(p, q)),
        ("coriolis C", lambda: model.coriolis(q, qd), lambda: pin.computeCoriolisMatrix(pm, pd, q, qd),
         lambda: d.coriolis(p, q, qd)),
        ("gravity g", lambda: model.gravity(q), lambda: pin.computeGeneralizedGravity(pm, pd, q),
         lambda: d.gravity(p, q)),
        ("nonlinear_effects", lambda: model.nonlinear_effects(q, qd), lambda: pin.nonLinearEffects(pm, pd, q, qd),
         lambda: d.ne(p, q, qd, np.zeros(3), g0)),
        ("inverse_dynamics", lambda: model.inverse_dynamics(q, qd, qdd), lambda: pin.rnea(pm, pd, q, qd, qdd),
         lambda: d.ne(p, q, qd, qdd, g0)),
        ("  Lagrange: B qdd + C qd + g", None, None, lambda: d.inverse_dynamics(p, q, qd, qdd)),
        ("forward_dynamics", lambda: model.forward_dynamics(q, qd, tau), lambda: pin.aba(pm, pd, q, qd, tau),
         lambda: np.linalg.solve(d.inertia(p, q), tau - d.ne(p, q, qd, np.zeros(3), g0))),
        ("kinetic_energy", lambda: model.kinetic_energy(q, qd), lambda: pin.computeKineticEnergy(pm, pd, q, qd),
         lambda: d.kinetic_energy(p, q, qd)),
        ("potential_energy", lambda: model.potential_energy(q), lambda: pin.computePotentialEnergy(pm, pd, q),
         lambda: d.potential_energy(p, q)),
        ("operational_space", lambda: model.operational_space(q, qd), None, None),
    ]

    print(f"pinocchio {pin.__version__}, numpy {np.__version__}; microseconds per call, "
          f"median of {REPEATS} repeats")
    print(f"{'function':32s} {'RppModel':>10s} {'pinocchio':>10s} {'numpy':>10s}")
    for name, wrapped, raw, numpy_version in rows:
        cells = [cost_us(f) if f is not None else None for f in (wrapped, raw, numpy_version)]
        text = " ".join(f"{c:10.2f}" if c is not None else f"{'-':>10s}" for c in cells)
        print(f"{name:32s} {text}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
