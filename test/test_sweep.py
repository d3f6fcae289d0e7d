"""Offline runs and sweeps (issue 12, "Sweeps"): the plain loop of rpp_control.offline equals
a lockstep DDS run bit for bit, and rpp_control.sweep runs many of them on any executor.

The DDS runs are short (0.3 s of sim time) and in-process, through the harness as users run
them; the offline ones are compared with them array by array (np.array_equal)."""

from __future__ import annotations

import csv
import math
import re
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from rpp_control.cli import main as rpp
from rpp_control.offline import run_offline
from rpp_control.scenario import Scenario
from rpp_control.harness import node_specs
from rpp_control.sweep import _parameter_label, apply_variant, grid, plot, summary_row, sweep, write_csv

DURATION = 0.3
IN_CONTACT = "rpp_sim.q0=[0.0, 0.0, 0.1]"      # x = 0.65 m: 5 cm beyond the wall at 0.6 m from t = 0
#: What the comparison covers: (signal, field) of the bag's arrays.
COMPARED = [("joint_states", f) for f in ("t", "position", "velocity", "effort")] + [
    ("effort_command", "effort"), ("controller_error", "position"), ("controller_error", "velocity"),
    ("controller_reference", "position"), ("controller_reference", "velocity"), ("controller_reference", "effort"),
    ("controller_state", "position"), ("contact_wrench", "t"), ("contact_wrench", "force"),
    ("cartesian_reference", "x"), ("cartesian_reference", "xdot"), ("cartesian_reference", "xddot"),
    ("admittance_state", "position"), ("admittance_state", "velocity")]
KP = "rpp_controller.joint_pd.kp"
KD = "rpp_controller.joint_pd.kd"


def _same(dds: np.ndarray, offline: np.ndarray) -> bool:
    """Bit for bit; two signals without any message are the same whatever their empty shape."""
    if dds.size == 0 and offline.size == 0:
        return True
    return dds.shape == offline.shape and bool(np.array_equal(dds, offline))


def _figures(row: dict) -> dict:
    """A row without what depends on the machine (wall time, real-time factor)."""
    return {k: v for k, v in row.items() if k not in ("wall_time_s", "real_time_factor")}


# --- offline runs = DDS runs ---------------------------------------------------------------------
@pytest.mark.parametrize("name, overrides, contact", [
    ("exp1_joint_pd_step", [], False),                       # joint space
    ("exp9_operational_pd_gravity", [], False),              # operational space (FK of the reference, J_A)
    ("exp17_force_p", [IN_CONTACT], True),                   # the wall and a law that reads h_e, dt = 0.5 ms
    ("exp16a_admittance_soft_wall", [IN_CONTACT], True),     # the admittance outer loop: a third node
])
def test_offline_run_equals_the_dds_run_bit_for_bit(rpp_harness, name, overrides, contact):
    scenario = Scenario.load(name).with_overrides(overrides)
    dds = rpp_harness.run(scenario, duration=DURATION)
    offline = run_offline(scenario, duration=DURATION)
    assert dds.status["status"] == offline.status["status"] == "done"
    dt = float(scenario.parameters["rpp_sim"]["dt"])
    assert offline.steps == dds.steps == round(DURATION / dt)
    assert len(offline.q) == offline.steps + 1                   # t = 0 ... duration, the final state too
    differing = [(key, field) for key, field in COMPARED
                 if not _same(dds.signals[key][field], offline.signals[key][field])]
    assert differing == []
    assert np.array_equal(offline.q, dds.q) and np.array_equal(offline.qdot, dds.qdot)
    assert np.array_equal(offline.command, dds.command)
    for count in ("saturated_steps", "dropped_commands", "safe_behavior_steps"):
        assert offline.status[count] == dds.status[count]
    force = np.abs(offline.signals["contact_wrench"]["force"]).max()
    assert (force > 0.05) if contact else force == 0.0           # the wall really pushed where it should
    if name.startswith("exp16a"):
        assert len(offline.signals["cartesian_reference"]["x"]) == offline.steps + 1   # one frame per state
    expected = {k: v for k, v in dds.summary().items() if k not in ("bag", "wall_time_s", "real_time_factor")}
    got = offline.summary()
    assert {k: got[k] for k in expected} == expected
    assert got["wall_time_s"] > 0 and got["real_time_factor"] > 0


def test_offline_refuses_what_it_cannot_reproduce_in_one_line():
    cases = {
        ("rpp_sim.mode=realtime",): "real-time run follows the wall clock",
        ("rpp_controller.reference.type=topic", "rpp_controller.reference.topic_rate=100"): "no node of the scenario",
        ("rpp_controller.controller=impedance", "rpp_sim.publish_rate.contact_wrench=100"): "skips states",
        ("rpp_controller.joint_pd.kpp=[1, 1, 1]",): "did you mean 'rpp_controller.joint_pd.kp'",
        ("rpp_sim.q0=[9.0, 0.0, 0.0]",): "rpp_sim: q0 = \\[9.0, 0.0, 0.0\\] is outside the joint limits",
    }
    for overrides, reason in cases.items():
        with pytest.raises(ValueError, match=reason) as error:
            run_offline(Scenario.load("exp1_joint_pd_step").with_overrides(list(overrides)), duration=0.1)
        assert "\n" not in str(error.value)


# --- grid ----------------------------------------------------------------------------------------
def test_grid_is_the_cartesian_product_last_key_fastest():
    variants = grid({KP: [[10.0, 10.0, 10.0], [50.0, 50.0, 50.0]], KD: [[1.0], [2.0], [3.0]]})
    assert len(variants) == 6
    assert variants[0] == {KP: [10.0, 10.0, 10.0], KD: [1.0]}
    assert variants[1] == {KP: [10.0, 10.0, 10.0], KD: [2.0]}
    assert variants[5] == {KP: [50.0, 50.0, 50.0], KD: [3.0]}
    assert len({repr(v) for v in variants}) == 6
    assert grid({}) == [{}]
    with pytest.raises(ValueError, match="no alternatives"):
        grid({KP: []})


# --- sweeps --------------------------------------------------------------------------------------
SMALL_GRID = {KP: [[100.0, 100.0, 100.0], [400.0, 380.0, 250.0]], KD: [[20.0, 20.0, 20.0], [30.0, 40.0, 15.0]]}
SWEEP_DURATION = 0.5


def test_sweep_on_the_local_pool_equals_single_runs_and_a_dds_run(rpp_harness):
    variants = grid(SMALL_GRID)
    rows = sweep("exp1_joint_pd_step", variants, jobs=2, duration=SWEEP_DURATION)
    assert [row["variant"] for row in rows] == [0, 1, 2, 3]
    assert all(row["status"] == "done" and row["steps"] == 500 for row in rows)
    base = Scenario.load("exp1_joint_pd_step")
    for variant, row in zip(variants, rows):
        assert {k: row[k] for k in variant} == variant
        single = summary_row(run_offline(apply_variant(base, variant), duration=SWEEP_DURATION))
        assert _figures(row) == {"variant": row["variant"], **variant, **_figures(single)}
    assert len({row["final_q.theta1"] for row in rows}) == 4     # the gains make a difference
    # variant 3 over DDS (its overrides as rpp run --set gives them): the same final state, bit for bit
    dds = rpp_harness.run(base.with_overrides([f"{KP}=[400.0, 380.0, 250.0]", f"{KD}=[30.0, 40.0, 15.0]"]),
                          duration=SWEEP_DURATION)
    assert [rows[3][f"final_q.{joint}"] for joint in ("theta1", "d2", "d3")] == dds.q[-1].tolist()
    assert rows[3]["max_torque.theta1"] == float(np.abs(dds.command[:, 0]).max())


class CountingExecutor(ThreadPoolExecutor):
    """A thread pool that counts what is submitted to it (a real executor)."""

    def __init__(self, workers: int) -> None:
        super().__init__(workers)
        self.submitted = 0

    def submit(self, fn, /, *args, **kwargs):
        self.submitted += 1
        return super().submit(fn, *args, **kwargs)


def test_an_executor_given_runs_every_variant_with_the_same_results():
    variants = grid(SMALL_GRID)
    with CountingExecutor(2) as executor:
        threaded = sweep("exp1_joint_pd_step", variants, executor=executor, duration=SWEEP_DURATION)
        assert executor.submitted == len(variants)
    local = sweep("exp1_joint_pd_step", variants, jobs=1, duration=SWEEP_DURATION)
    assert [_figures(r) for r in threaded] == [_figures(r) for r in local]
    with pytest.raises(ValueError, match="jobs or executor"):
        sweep("exp1_joint_pd_step", variants, executor=ThreadPoolExecutor(1), jobs=2)


def test_a_failed_variant_gives_a_failed_row_and_the_others_run():
    variants = [{KP: [10000000.0, 10000000.0, 10000000.0]}, {KP: [-1.0, -1.0, -1.0]}, {KP: [400.0, 380.0, 250.0]},
                {"duration": 0.2}]
    rows = sweep("exp1_joint_pd_step", variants, jobs=2, duration=SWEEP_DURATION)
    assert [row["status"] for row in rows] == ["failed", "failed", "done", "done"]
    assert "the simulation diverged" in rows[0]["reason"] and rows[0]["steps"] == 0
    assert math.isnan(rows[0]["final_error.theta1"])
    assert "must be >= 0.0, got -1.0" in rows[1]["reason"] and "joint_pd.kp" in rows[1]["reason"]
    assert rows[2]["steps"] == 500 and rows[2]["reason"] == "" and rows[2]["final_error.theta1"] < 0.01
    assert rows[3]["steps"] == 200                                  # a variant's own duration wins


def test_an_unknown_parameter_is_refused_up_front_naming_the_closest():
    variants = [{KP: [100.0, 100.0, 100.0]}, {"rpp_controller.joint_pd.kpp": [1.0, 1.0, 1.0]}]
    with CountingExecutor(1) as executor:
        with pytest.raises(ValueError, match=r"variant 1: unknown parameter 'rpp_controller\.joint_pd\.kpp'.*"
                                             r"did you mean 'rpp_controller\.joint_pd\.kp'"):
            sweep("exp1_joint_pd_step", variants, executor=executor)
        with pytest.raises(ValueError, match="runs no rpp_admittance"):
            sweep("exp1_joint_pd_step", [{"rpp_admittance.k_pt": [2.0]}], executor=executor)
        with pytest.raises(ValueError, match="cannot be swept"):
            sweep("exp1_joint_pd_step", [{"rpp_sim.duration": 1.0}], executor=executor)
        assert executor.submitted == 0                               # nothing ran


def test_csv_holds_every_row_and_figure_exactly(tmp_path):
    rows = sweep("exp1_joint_pd_step", [{KP: [100.0, 100.0, 100.0]}, {KP: [-1.0, -1.0, -1.0]}], jobs=1,
                 duration=0.1)
    path = write_csv(rows, tmp_path / "rows.csv")
    with open(path, newline="") as stream:
        read = list(csv.DictReader(stream))
    assert len(read) == 2
    assert read[0][KP] == "[100.0, 100.0, 100.0]" and read[1]["status"] == "failed"
    assert float(read[0]["final_q.d2"]) == rows[0]["final_q.d2"]   # every digit
    assert read[1]["final_q.d2"] == ""                             # a refused variant has no figures
    assert plot(rows, KP, ["final_error", "max_torque.d2"], tmp_path / "rows.svg").stat().st_size > 1000



def test_a_long_parameter_description_wraps_under_the_plot_and_loses_no_word():
    label = _parameter_label("rpp_sim.wall.stiffness")
    name, *lines = label.splitlines()
    assert name == "rpp_sim.wall.stiffness" and len(lines) >= 3      # the description is 290 characters
    assert max(map(len, lines)) <= 88
    assert " ".join(lines) == f"({node_specs('rpp_sim')['wall.stiffness'].description})"


# --- the command line ------------------------------------------------------------------------------
def test_cli_writes_the_csv_and_a_png(tmp_path, capsys):
    table, figure = tmp_path / "out" / "sweep.csv", tmp_path / "out" / "sweep.png"
    code = rpp(["sweep", "exp1_joint_pd_step", "--set-grid", f"{KP}=[[100,100,100],[400,380,250],[800,800,800]]",
                "--set-grid", f"{KD}=[20],[30]", "--set", "rpp_controller.joint_pd.gravity_compensation=measured",
                "--duration", "0.2", "--jobs", "2", "--csv", str(table), "--plot", str(figure),
                "--x", f"{KP}[0]", "--y", "final_error", "--y", "max_torque.theta1"])
    out = capsys.readouterr().out
    assert code == 0
    with open(table, newline="") as stream:
        rows = list(csv.DictReader(stream))
    assert len(rows) == 6 and all(row["status"] == "done" and row["steps"] == "200" for row in rows)
    assert [row[KD] for row in rows[:2]] == ["[20]", "[30]"]
    variant_lines = [line for line in out.splitlines() if re.match(r"^  \d+  ", line)]
    assert len(variant_lines) == 6 and all(" done " in line for line in variant_lines)   # one line per variant
    assert "6 variants (0 failed)" in out
    data = figure.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    import matplotlib.image

    height, width, _ = matplotlib.image.imread(str(figure)).shape
    assert height > 300 and width > 300


def test_cli_errors_are_one_line(capsys):
    for argv, reason in (
            (["--set-grid", "rpp_controller.joint_pd.kpp=[[1,1,1]]"], "did you mean 'rpp_controller.joint_pd.kp'"),
            (["--set-grid", f"{KP}=[10,10,10]"], "given 3 times"),
            (["--set-grid", f"{KP}=[[10,10,10]]", "--plot", "x.gif"], "must end in .png, .svg or .pdf"),
            (["--set-grid", f"{KP}=[[10,10,10]]", "--plot", "x.png", "--y", "max_eror"], "did you mean 'max_error'")):
        assert rpp(["sweep", "exp1_joint_pd_step", *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("rpp: error:") and reason in err[0], err
