"""``rpp plot`` and ``rpp figures``: every shipped scenario, run briefly over DDS through the
harness, renders the report's figure grid with the panels its kind of run calls for (checked on
the matplotlib objects, not the pixels), in valid PNG, SVG and PDF files; ``figures_main`` runs
scenarios in parallel and indexes their figures with the report's figure numbers."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from rpp_control.figures import figures_main, report_reference
from rpp_control.plots import FRAME0_AXES, plot_main, plot_run, run_data, save_figure
from rpp_control.scenario import Scenario, available_scenarios, scenario_dir

SHORT = 0.3          # s of sim time per run
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
JOINT_LAWS = {"joint_pd", "inverse_dynamics", "adaptive"}
INTERACTION_LAWS = {"compliance", "impedance", "force", "parallel"}


def expected_kind(scenario: Scenario) -> dict:
    """What the figure must show, from the scenario file alone (not from the plotting code)."""
    ctrl = scenario.node_parameters("rpp_controller")
    sim = scenario.node_parameters("rpp_sim")
    law = ctrl["controller"]
    link = ctrl.get("robot") == "link1dof"
    operational = law not in JOINT_LAWS or ctrl.get("reference.space") == "operational"
    return {"law": law, "link": link, "operational": operational, "adaptive": law == "adaptive",
            "interaction": law in INTERACTION_LAWS or bool(sim.get("wall.enabled")),
            "admittance": "rpp_admittance" in scenario.nodes, "force_law": law in ("force", "parallel")}


def panels(fig, key: str) -> list:
    return [ax for ax in fig.axes if ax.get_gid() == key]


def check_figure(fig, scenario: Scenario) -> None:
    kind = expected_kind(scenario)
    joints = ("q",) if kind["link"] else ("theta1", "d2", "d3")
    units = {"theta1": "rad", "q": "rad", "d2": "m", "d3": "m"}
    torque_units = {"theta1": "[N m]", "q": "[N m]", "d2": "[N]", "d3": "[N]"}
    title = fig.get_suptitle()
    assert scenario.name in title and f"law {kind['law']}" in title
    for ax in fig.axes:                                   # units on every axis label; sim time along x
        assert re.search(r"\[[^\]]+\]", ax.get_ylabel()), (ax.get_title(), ax.get_ylabel())
        assert ax.get_xlabel() == "t [s]"
        assert ax.lines, f"empty panel {ax.get_title()}"
    expected_rows = []
    if kind["operational"]:
        x = panels(fig, "x")
        assert len(x) == 3
        for ax, a in zip(x, FRAME0_AXES):
            assert ax.get_title().startswith(f"{a}: x vs x_d") and ax.get_ylabel() == f"{a} [m]"
            labels = [line.get_label() for line in ax.lines]
            assert "x" in labels and ("x_F" if kind["law"] == "force" else "x_d") in labels
        error = panels(fig, "error")
        assert len(error) == 3 and all("[m]" in ax.get_ylabel() for ax in error)
        expected_rows += ["x", "error"]
    else:
        q = panels(fig, "q")
        assert [ax.get_title() for ax in q] == [f"{j}: q and q_d" for j in joints]
        assert [ax.get_ylabel() for ax in q] == [f"{j} [{units[j]}]" for j in joints]
        assert all({"q", "q_d"} <= {line.get_label() for line in ax.lines} for ax in q)
        error = panels(fig, "error")
        assert [ax.get_ylabel() for ax in error] == [f"q_d - q [{units[j]}]" for j in joints]
        expected_rows += ["q", "error"]
    torque = panels(fig, "torque")
    assert [ax.get_ylabel()[-len(torque_units[j]):] for ax, j in zip(torque, joints)] == \
        [torque_units[j] for j in joints] and len(torque) == len(joints)
    expected_rows.append("torque")
    x_t = panels(fig, "x_t")
    assert len(x_t) == (3 if kind["admittance"] else 0)
    if kind["admittance"]:
        assert all("compliant frame x_t" in ax.get_title() and "[m]" in ax.get_ylabel() for ax in x_t)
        expected_rows.append("x_t")
    h_e = panels(fig, "h_e")
    assert len(h_e) == (3 if kind["interaction"] else 0)
    if kind["interaction"]:
        assert all("h_e" in ax.get_title() and ax.get_ylabel().endswith("[N]") for ax in h_e)
        if kind["force_law"]:                             # h_e against f_d, from the scenario's parameters
            f_d = np.asarray(scenario.node_parameters("rpp_controller")[f"{kind['law']}.f_d"], dtype=float)
            for ax, value in zip(h_e, f_d):
                lines = [line for line in ax.lines if line.get_label() == "f_d"]
                assert len(lines) == 1 and np.allclose(lines[0].get_ydata(), value)
        x_normal = panels(fig, "x")[FRAME0_AXES.index(scenario.node_parameters("rpp_sim")["wall.axis"])]
        assert "wall" in [line.get_label() for line in x_normal.lines]
        expected_rows.append("h_e")
    pi_hat = panels(fig, "pi_hat")
    assert len(pi_hat) == (1 if kind["adaptive"] else 0)
    if kind["adaptive"]:
        ax = pi_hat[0]
        assert "pi_hat" in ax.get_title() and "pi_hat" in ax.get_ylabel()
        dashed = [line for line in ax.lines if line.get_linestyle() == "--"]
        if kind["link"]:                                  # the true values, dashed
            assert sorted(float(line.get_ydata()[0]) for line in dashed) == pytest.approx([0.1, 0.2, 1.962])
            assert {line.get_label() for line in ax.lines} >= {"I_hat", "F_hat", "G_hat"}
        else:
            assert not dashed and len(ax.lines) > 3
        expected_rows.append("pi_hat")
    assert len(fig.axes) == sum(len(panels(fig, k)) for k in expected_rows)
    assert {ax.get_gid() for ax in fig.axes} == set(expected_rows)


@pytest.mark.parametrize("name", available_scenarios())
def test_every_scenario_plots(rpp_harness, tmp_path: Path, name: str) -> None:
    scenario = Scenario.load(name)
    result = rpp_harness.run(scenario, duration=SHORT)
    fig = plot_run(result.bag)          # the scenario comes from the bag alone (name, parameter events)
    check_figure(fig, scenario)
    assert run_data(fig).description == scenario.description
    out = save_figure(fig, tmp_path / f"{name}.png", dpi=50)
    data = out.read_bytes()
    assert data.startswith(PNG_SIGNATURE) and len(data) > 1000
    assert fig.get_figwidth() >= 7.5 and fig.get_figheight() >= 4


def test_plot_main_writes_png_svg_pdf(rpp_harness, tmp_path: Path, capsys, monkeypatch) -> None:
    scenario = Scenario.load("exp15b_impedance_stiff_wall")
    result = rpp_harness.run(scenario, duration=SHORT)
    bag = tmp_path / "run.mcap"                 # a name that is no scenario's
    bag.write_bytes(result.bag.read_bytes())
    assert plot_main([str(bag)]) == 0           # default: the bag's name with .png
    assert bag.with_suffix(".png").read_bytes().startswith(PNG_SIGNATURE)
    assert plot_main([str(bag), "-o", str(tmp_path / "fig.svg")]) == 0
    svg = (tmp_path / "fig.svg").read_text()
    assert svg.lstrip().startswith("<?xml") and "<svg" in svg and svg.rstrip().endswith("</svg>")
    assert plot_main([str(bag), "-o", str(tmp_path / "fig.pdf"), "--scenario", "exp15b_impedance_stiff_wall"]) == 0
    pdf = (tmp_path / "fig.pdf").read_bytes()
    assert pdf.startswith(b"%PDF-") and b"%%EOF" in pdf[-64:]
    assert plot_main([str(bag), "-o", str(tmp_path / "fig.jpg")]) == 2
    assert plot_main([str(tmp_path / "missing.mcap")]) == 2
    capsys.readouterr()

    def check(fig) -> None:                      # an impedance run against the stiff wall, whatever the source
        title = fig.get_suptitle()
        assert "law impedance" in title and "kp [300, 1000, 300]" in title and "K 200 N/m" in title
        assert len(panels(fig, "h_e")) == 3 and len(panels(fig, "x")) == 3 and not panels(fig, "x_t")

    fig = plot_run(bag)
    check(fig)
    # bags carry the scenario that ran
    assert run_data(fig).sources[:2] == ["scenario: run metadata", "parameters: run metadata"]
    assert run_data(fig).name == scenario.name and run_data(fig).description == scenario.description
    # without run metadata (older bags, or the reader missing): the recorded /parameter_events alone
    monkeypatch.setattr("rpp_control.plots._run_metadata", lambda bag: None)
    fig = plot_run(bag)
    assert run_data(fig).sources == ["parameters: parameter events"] and run_data(fig).name == "run"
    check(fig)
    # and without any parameters: what the topics tell (a frame-0 reference, a contact force)
    monkeypatch.setattr("rpp_control.plots._parameter_events", lambda messages: ({}, []))
    fig = plot_run(bag)
    assert run_data(fig).sources == ["topics only"] and "law unknown" in fig.get_suptitle()
    assert [len(panels(fig, k)) for k in ("x", "error", "h_e", "torque")] == [3, 3, 3, 3]


def test_figure_numbers_from_the_scenario_headers() -> None:
    got = {name: report_reference(scenario_dir() / f"{name}.yaml")["figure"] for name in available_scenarios()}
    assert got["exp1_joint_pd_step"] == "1"
    assert got["exp14_compliance_stiff_wall"] == "13, 14"
    assert got["exp12b_adaptive_link_square_acceleration"] == "24-26"
    assert got["exp10b_operational_pd_desired_gravity"] == "11 (p. 18)"
    assert got["exp6b_inverse_dynamics_saturation"] == "text after figure 6"
    assert got["adaptive_arm_wrong_model"] == "beyond the report"
    assert all(v != "—" for v in got.values())


def _header_text(name: str) -> str:
    """The scenario file's leading comment lines, joined (read here, not by figures.py)."""
    lines = []
    for line in (scenario_dir() / f"{name}.yaml").read_text().splitlines():
        if not line.startswith("#"):
            break
        lines.append(line.lstrip("#").strip())
    return " ".join(lines)


def _numbers(text: str) -> list[float]:
    return [float(v) for v in re.findall(r"-?\d+(?:\.\d+)?(?:e-?\d+)?", text)]


def test_figures_main_runs_in_parallel_and_indexes(tmp_path: Path, capsys) -> None:
    """Five short runs, two at a time: the index has each one's report figure, its figure, the
    report's statement from the scenario header (not the description), and the headline numbers:
    exp2's steady offset next to the balance K_P (q_d - q) = g(q), exp17's force error f_d - h_e
    next to the analytic rest force (the header's f = 0.06190 N for f_d = 0.07 N)."""
    names = ["exp1_joint_pd_step", "exp2_joint_pd_no_gravity", "exp12a_adaptive_link_cubic",
             "exp14_compliance_stiff_wall", "exp17_force_p"]
    out = tmp_path / "figures"
    assert figures_main([*names, "--out", str(out), "--duration-scale", "0.05", "--jobs", "2"]) == 0
    printed = capsys.readouterr().out
    progress = re.findall(r"^\[(\d)/5\] (\S+) done in [\d.]+ s$", printed, re.M)
    assert sorted(n for _, n in progress) == sorted(names) and sorted(k for k, _ in progress) == list("12345")
    for name in names:
        assert (out / f"{name}.png").read_bytes().startswith(PNG_SIGNATURE)
    index = (out / "index.md").read_text()
    rows = {line.split(" | ")[0].lstrip("| ").split(" ")[0]: line for line in index.splitlines()
            if re.match(r"\| exp\d", line)}
    assert list(rows) == names
    cells = {name: [c.strip() for c in row.strip("|").split(" | ")] for name, row in rows.items()}
    for name, figure in [("exp1_joint_pd_step", "1"), ("exp2_joint_pd_no_gravity", "2"),
                         ("exp12a_adaptive_link_cubic", "24-26"), ("exp14_compliance_stiff_wall", "13, 14"),
                         ("exp17_force_p", "19")]:
        assert cells[name][1] == figure and cells[name][2] == f"[{name}.png]({name}.png)"
        statement, header = cells[name][5], _header_text(name)
        # the header's text after its "Report experiment N (section S, figure F):" reference
        assert len(statement) > 20 and header.lower().endswith(statement.lower()), (statement, header)
        assert statement != Scenario.load(name).description
    assert cells["exp2_joint_pd_no_gravity"][5].startswith("The same PD without gravity compensation: a steady-state")
    assert "final \\|e\\|" in rows["exp1_joint_pd_step"]
    assert "rest x =" in rows["exp14_compliance_stiff_wall"] and "(compliance)" in rows["exp14_compliance_stiff_wall"]
    assert "true I 0.1, F 0.2, G 1.962" in rows["exp12a_adaptive_link_cubic"]

    # exp2: the steady offset, measured and predicted; the prediction e (3 digits) balances
    # K_P e = g(q_d - e) to its rounding, theta1 about 0.017 rad as the report says
    from rpp_sim.model import RppModel

    measured, predicted = cells["exp2_joint_pd_no_gravity"][3], cells["exp2_joint_pd_no_gravity"][4]
    assert "steady offset q_d - q (" in measured
    offset = np.array(_numbers(predicted.split("steady offset (")[1].split(")")[0]))
    kp, q_d = np.array([400.0, 380.0, 250.0]), np.array([0.3, -0.1, 0.1])
    assert kp * offset == pytest.approx(RppModel().gravity(q_d - offset), rel=2e-3, abs=1e-9), offset
    assert 0.015 < offset[0] < 0.02 and abs(offset[1]) < 1e-9 and 0 < offset[2] < 1e-3, offset
    # exp17 (force P): the force error f_d - h_e; predicted 0.07 - 0.06190 N (the header's rest force)
    measured, predicted = cells["exp17_force_p"][3], cells["exp17_force_p"][4]
    assert "force error f_d - h_e = " in measured
    (error,) = _numbers(predicted.split("force error ")[1].split(" N")[0])
    assert error == pytest.approx(0.07 - 0.06190, abs=2e-5)
