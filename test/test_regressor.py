"""The Slotine-Li regressor Y(q, qd, qd_r, qdd_r) of each model (report 5.10) and its
base (identifiable) parameters. Pure numpy + Pinocchio, no DDS.

Tolerances are absolute, in N m / N: |tau| is of order 10 here (gravity of the arm),
so 1e-12 is ~1e-13 relative, a few ulps of the summed terms.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from rpp_sim.description import Link1DofParameters, RppParameters
from rpp_sim.model import ArmModel, Link1DofModel, RppModel

N = 30


def states(model: ArmModel, seed: int, n: int = N):
    """(q, qd, qd_r, qdd_r): q uniform within the joint limits (clipped to +-pi), the rest ~ N(0, 1)."""
    rng = np.random.default_rng(seed)
    lo, hi = np.maximum(model.q_min, -math.pi), np.minimum(model.q_max, math.pi)
    for _ in range(n):
        yield (rng.uniform(lo, hi), *rng.normal(size=(3, model.nq)))


@pytest.fixture(scope="module")
def arm() -> RppModel:
    return RppModel()


@pytest.fixture(scope="module")
def arm_friction() -> RppModel:
    return RppModel(RppParameters(fv=(0.3, 0.2, 0.1)))


def direct(model: ArmModel, q, qd, qd_r, qdd_r) -> np.ndarray:
    return model.inertia(q) @ qdd_r + model.coriolis(q, qd) @ qd_r + model.gravity(q)


def test_names_and_shapes(arm: RppModel) -> None:
    names = arm.dynamic_parameter_names()
    assert names[:10] == ("link1.m", "link1.mcx", "link1.mcy", "link1.mcz", "link1.Ixx", "link1.Ixy",
                          "link1.Iyy", "link1.Ixz", "link1.Iyz", "link1.Izz")
    assert names[10] == "link2.m" and names[20] == "link3.m"
    assert names[30:] == ("fv_theta1", "fv_d2", "fv_d3")
    assert len(arm.dynamic_parameter_names(False)) == 30
    assert arm.dynamic_parameters().shape == (33,) and arm.dynamic_parameters(False).shape == (30,)
    q, qd, qd_r, qdd_r = next(states(arm, 0))
    assert arm.slotine_li_regressor(q, qd, qd_r, qdd_r).shape == (3, 33)
    assert arm.slotine_li_regressor(q, qd, qd_r, qdd_r, friction=False).shape == (3, 30)


def test_pinocchio_parameter_order(arm: RppModel) -> None:
    """pi of a body is (m, m c, I about the joint frame's origin: xx, xy, yy, xz, yz, zz)."""
    p = RppParameters()
    pi = arm.dynamic_parameters(False)
    for i, (m, c, i_com) in enumerate(p.link_inertials()):
        body = pi[10 * i:10 * i + 10]
        inertia = i_com + m * (c @ c * np.eye(3) - np.outer(c, c))  # parallel-axis theorem
        assert body[0] == pytest.approx(m)
        assert np.allclose(body[1:4], m * c, atol=1e-15)
        assert np.allclose(body[4:], inertia[[0, 0, 1, 0, 1, 2], [0, 1, 1, 2, 2, 2]], atol=1e-15)


def test_rpp_regressor_is_b_qddr_plus_c_qdr_plus_g(arm: RppModel) -> None:
    pi = arm.dynamic_parameters(friction=False)
    for q, qd, qd_r, qdd_r in states(arm, 1):
        y = arm.slotine_li_regressor(q, qd, qd_r, qdd_r, friction=False)
        assert np.allclose(y @ pi, direct(arm, q, qd, qd_r, qdd_r), rtol=0, atol=1e-12)


def test_rpp_regressor_with_viscous_friction(arm_friction: RppModel) -> None:
    pi = arm_friction.dynamic_parameters()
    assert np.array_equal(pi[30:], [0.3, 0.2, 0.1])
    for q, qd, qd_r, qdd_r in states(arm_friction, 2):
        y = arm_friction.slotine_li_regressor(q, qd, qd_r, qdd_r)
        assert np.array_equal(y[:, 30:], np.diag(qd_r))
        expected = direct(arm_friction, q, qd, qd_r, qdd_r) + arm_friction.fv * qd_r
        assert np.allclose(y @ pi, expected, rtol=0, atol=1e-12)


def test_on_the_trajectory_it_is_rnea_plus_viscous_friction(arm: RppModel, arm_friction: RppModel) -> None:
    for model in (arm, arm_friction):
        for q, qd, qdd, _ in states(model, 3):
            assert np.allclose(model.slotine_li_regressor(q, qd, qd, qdd, False) @ model.dynamic_parameters(False),
                               model.inverse_dynamics(q, qd, qdd), rtol=0, atol=1e-12)
            assert np.allclose(model.slotine_li_regressor(q, qd, qd, qdd) @ model.dynamic_parameters(),
                               model.inverse_dynamics(q, qd, qdd) + model.fv * qd, rtol=0, atol=1e-12)


def test_regressor_does_not_depend_on_the_masses(arm: RppModel) -> None:
    wrong = RppModel(RppParameters().with_mass_scale((2, 1, 2)))
    pi, pi_wrong = arm.dynamic_parameters(), wrong.dynamic_parameters()
    assert not np.allclose(pi, pi_wrong)
    assert np.allclose(pi_wrong[0:10], 2 * pi[0:10]) and np.allclose(pi_wrong[10:20], pi[10:20])
    for q, qd, qd_r, qdd_r in states(arm, 4):
        assert np.array_equal(arm.slotine_li_regressor(q, qd, qd_r, qdd_r),
                              wrong.slotine_li_regressor(q, qd, qd_r, qdd_r))


# --- the 1-DoF link: the report's closed form ------------------------------------
def test_link1dof_closed_form() -> None:
    link = Link1DofModel()
    assert link.dynamic_parameter_names() == ("I", "F", "G")
    assert link.dynamic_parameter_names(False) == ("I", "G")
    assert np.allclose(link.dynamic_parameters(), [0.1, 0.2, 1.962], rtol=0, atol=1e-15)
    assert np.allclose(link.dynamic_parameters(False), [0.1, 1.962], rtol=0, atol=1e-15)
    # I is the inertia about the joint axis, gravity is +G sin q (hanging at q = 0), F is model.fv.
    assert link.inertia(np.array([0.7]))[0, 0] == pytest.approx(0.1, abs=1e-15)
    assert np.allclose(link.gravity(np.array([0.0])), 0.0, atol=1e-15)
    assert link.gravity(np.array([math.pi / 2]))[0] == pytest.approx(1.962, abs=1e-12)
    assert link.fv[0] == 0.2
    for q, qd, qd_r, qdd_r in states(link, 5):
        y = link.slotine_li_regressor(q, qd, qd_r, qdd_r)
        assert np.array_equal(y, [[qdd_r[0], qd_r[0], math.sin(q[0])]])
        assert np.array_equal(link.slotine_li_regressor(q, qd, qd_r, qdd_r, False), [[qdd_r[0], math.sin(q[0])]])
        expected = direct(link, q, qd, qd_r, qdd_r) + link.fv * qd_r
        assert np.allclose(y @ link.dynamic_parameters(), expected, rtol=0, atol=1e-12)
        assert np.allclose(link.slotine_li_regressor(q, qd, qd_r, qdd_r, False) @ link.dynamic_parameters(False),
                           direct(link, q, qd, qd_r, qdd_r), rtol=0, atol=1e-12)


def test_link1dof_closed_form_equals_the_generic_pinocchio_construction() -> None:
    for link in (Link1DofModel(), Link1DofModel(Link1DofParameters(inertia=0.3, mass=2.0, com_distance=0.25,
                                                                   viscous=0.05))):
        pi_gen = ArmModel.dynamic_parameters(link)
        names = ArmModel.dynamic_parameter_names(link)
        col = {n: i for i, n in enumerate(names)}
        # Map the 10 Pinocchio parameters of the link onto (I, F, G): the joint is about y and the
        # CoM at -d along z, so I = Iyy (about the joint origin) and G = m g d = -g mcz.
        g = link.params.g
        assert pi_gen[col["link.Iyy"]] == pytest.approx(link.params.inertia, abs=1e-15)
        assert -g * pi_gen[col["link.mcz"]] == pytest.approx(link.params.gravity_coefficient, abs=1e-14)
        assert pi_gen[col["link.mcx"]] == 0.0 and pi_gen[col["fv_q"]] == link.params.viscous
        for q, qd, qd_r, qdd_r in states(link, 6):
            y_gen = ArmModel.slotine_li_regressor(link, q, qd, qd_r, qdd_r)
            y = link.slotine_li_regressor(q, qd, qd_r, qdd_r)
            assert np.allclose(y_gen[:, col["link.Iyy"]], y[:, 0], rtol=0, atol=1e-14)
            assert np.allclose(y_gen[:, col["fv_q"]], y[:, 1], rtol=0, atol=0)
            assert np.allclose(-y_gen[:, col["link.mcz"]] / g, y[:, 2], rtol=0, atol=1e-14)
            assert np.allclose(y_gen @ pi_gen, y @ link.dynamic_parameters(), rtol=0, atol=1e-12)


# --- base parameters -------------------------------------------------------------
@pytest.mark.parametrize("friction", [True, False])
def test_base_parameters_reproduce_the_full_regressor(arm: RppModel, friction: bool) -> None:
    base = arm.base_parameters(friction)
    wrong = RppModel(RppParameters().with_mass_scale((2, 1, 2)))
    base_wrong = wrong.base_parameters(friction)
    assert base.rank == len(base.values) == len(base.combinations()) == base.matrix.shape[0]
    assert base.matrix.shape[1] == len(arm.dynamic_parameter_names(friction))
    # the rank of the stacked regressor at other states is the number of base parameters
    w = np.vstack([arm.slotine_li_regressor(*s, friction=friction) for s in states(arm, 7, 100)])
    assert np.linalg.matrix_rank(w) == base.rank == (10 if friction else 7)
    # the structure is the kinematics' (same for a wrong model), the values are the model's
    assert base_wrong.independent == base.independent and np.array_equal(base_wrong.matrix, base.matrix)
    assert not np.allclose(base_wrong.values, base.values)
    assert np.allclose(base.of(wrong.dynamic_parameters(friction)), base_wrong.values, rtol=0, atol=1e-15)
    for model, b in ((arm, base), (wrong, base_wrong)):
        pi = model.dynamic_parameters(friction)
        for s in states(model, 8):
            y = model.slotine_li_regressor(*s, friction=friction)
            assert np.allclose(b.regressor(y) @ b.values, y @ pi, rtol=0, atol=1e-10)
    # any pi: Y pi depends on pi only through beta
    pi = np.random.default_rng(9).normal(size=base.matrix.shape[1])
    assert np.allclose(base.regressor(w) @ base.of(pi), w @ pi, rtol=0, atol=1e-10)


def test_base_parameters_of_the_arm(arm: RppModel) -> None:
    base = arm.base_parameters()
    combos = dict(zip(base.combinations(), base.values))
    assert set(combos) == {"link1.mcx + link2.mcx", "link1.mcy + link2.mcy",
                           "link1.Izz + 0.8 link2.mcx + link2.Izz + link3.Iyy",
                           "link2.m", "link3.m", "link3.mcx", "link3.mcz", "fv_theta1", "fv_d2", "fv_d3"}
    p = RppParameters()
    assert combos["link1.mcx + link2.mcx"] == pytest.approx(p.m1 * p.l1 / 2)
    assert combos["link2.m"] == pytest.approx(p.m2) and combos["link3.m"] == pytest.approx(p.m3)
    assert "link1.m" in base.unidentifiable and "link2.Ixx" in base.unidentifiable
    assert len(base.unidentifiable) == 19


def test_base_parameters_of_the_link() -> None:
    base = Link1DofModel().base_parameters()
    assert base.combinations() == ["I", "F", "G"] and np.allclose(base.values, [0.1, 0.2, 1.962])
    assert base.unidentifiable == ()


def test_regressor_cost(arm: RppModel) -> None:
    """Not a benchmark: a loose guard that one call stays far below the 1 ms control period."""
    import time

    q, qd, qd_r, qdd_r = next(states(arm, 10))
    t0 = time.perf_counter()
    for _ in range(200):
        arm.slotine_li_regressor(q, qd, qd_r, qdd_r)
    assert (time.perf_counter() - t0) / 200 < 2e-4


# --- CLI -------------------------------------------------------------------------
def test_cli_model_base_parameters(capsys: pytest.CaptureFixture[str]) -> None:
    from rpp_control.cli import main

    assert main(["model", "--base-parameters"]) == 0
    out = capsys.readouterr().out
    assert "10 of the 33 dynamic parameters are identifiable" in out
    assert "link1.Izz + 0.8 link2.mcx + link2.Izz + link3.Iyy" in out


def test_cli_base_parameters_use_the_robot_file(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    from rpp_control.cli import main

    robot = tmp_path / "robot.yaml"
    robot.write_text("m2: 2.2356\nfv: [0.3, 0.2, 0.1]\n")
    assert main(["model", "--robot", str(robot), "--base-parameters"]) == 0
    lines = capsys.readouterr().out.splitlines()
    value = {ln.split()[1]: ln.split()[-1] for ln in lines if ln.strip().startswith("beta")}
    assert value["link2.m"] == "2.2356" and value["fv_theta1"] == "0.3" and value["fv_d3"] == "0.1"
