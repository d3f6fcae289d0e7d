"""``rpp run``: progress on a terminal for runs longer than a few seconds, quiet when its
output is not a terminal (a pipe, a CI log); ``--from-bag`` runs a recorded scenario again;
``rpp scenarios`` lists them in the report's order; a run never loads matplotlib.
(How a run stops under signals: ``test_faults.py``.)"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path


from rpp_control.cli import PROGRESS_MIN_S, _Progress, main as rpp
from rpp_control.scenario import scenario_dir
from rpp_msgs_py.dds import DomainLease, localhost_env

RPP = Path(sys.executable).with_name("rpp")


def test_the_progress_line_shows_sim_time_share_and_real_time_factor(capsys):
    progress = _Progress(8.0)
    progress({"status": "waiting", "t": 0.0})                        # nothing before the run
    progress({"status": "running", "t": 2.0, "real_time_factor": 1.5})
    progress.close()
    out = capsys.readouterr().out
    assert "t =   2.000 s of 8 s ( 25 %), real-time factor 1.50" in out and out.count("\r") == 3     # the line, then cleared


def _run(tmp_path: Path, on_a_terminal: bool) -> str:
    with DomainLease() as domain:
        command = [str(RPP), "run", "exp1_joint_pd_step", "--duration", str(PROGRESS_MIN_S + 1.0), "--in-process",
                   "--bag", str(tmp_path / ("tty.mcap" if on_a_terminal else "pipe.mcap"))]
        if on_a_terminal:          # script(1) gives the command a pseudo-terminal
            command = ["script", "-qec", " ".join(command), os.devnull]
        env = {**localhost_env(domain), "ROS_DOMAIN_ID": str(domain)}
        done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert done.returncode == 0, done.stdout + done.stderr
    return done.stdout


def test_rpp_run_shows_progress_on_a_terminal_only(tmp_path):
    progress = f"s of {PROGRESS_MIN_S + 1.0:g} s ("
    assert progress not in _run(tmp_path, on_a_terminal=False)
    assert progress in _run(tmp_path, on_a_terminal=True)


def test_a_run_from_a_bag_repeats_the_recorded_run_exactly(tmp_path, capsys):
    """--from-bag takes the scenario (with its overrides and duration) from the bag's
    metadata; in lockstep the new bag's trajectories equal the old one's, bit for bit."""
    import numpy as np

    from rpp_control.cli import main
    from rpp_control.results import load_signals

    first, again = tmp_path / "first.mcap", tmp_path / "again.mcap"
    assert main(["run", "exp6_inverse_dynamics_quintic", "--duration", "0.6", "--in-process", "--bag", str(first),
                 "--set", "rpp_controller.inverse_dynamics.kp=[500, 380, 250]"]) == 0
    assert main(["run", "--from-bag", str(first), "--in-process", "--bag", str(again)]) == 0
    a, b = load_signals(first), load_signals(again)
    assert len(a["joint_states"]["t"]) == len(b["joint_states"]["t"]) == 601
    for key in ("joint_states", "effort_command"):
        for field in ("position", "velocity", "effort"):
            assert np.array_equal(a[key][field], b[key][field]), (key, field)
    assert main(["run", "--from-bag", str(first), "--bag", str(first)]) == 2          # never over the original
    assert "would write over it" in capsys.readouterr().err


_LOADED_AFTER_RUN_THEN_PLOT = """
import json, sys
from rpp_control.cli import main
code = main(["run", "exp1_joint_pd_step", "--duration", "0.3", "--in-process", "--bag", sys.argv[1]])
after_run = "matplotlib" in sys.modules
from rpp_control.plots import plot_run
plot_run(sys.argv[1])
print(json.dumps({"code": code, "after_run": after_run, "after_plot": "matplotlib" in sys.modules}))
"""


def test_rpp_run_and_its_summary_never_import_matplotlib(tmp_path):
    """Only drawing a figure imports matplotlib: ``rpp run`` (its parser holds ``rpp plot``
    too) stays about 30 MB smaller, under issue 12's 150 MB with the summary read back."""
    import json

    with DomainLease() as domain:
        env = {**localhost_env(domain), "ROS_DOMAIN_ID": str(domain)}
        done = subprocess.run([sys.executable, "-c", _LOADED_AFTER_RUN_THEN_PLOT, str(tmp_path / "run.mcap")],
                              env=env, capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert done.returncode == 0, done.stdout + done.stderr
    loaded = json.loads(done.stdout.strip().splitlines()[-1])
    assert loaded == {"code": 0, "after_run": False, "after_plot": True}, loaded


def test_rpp_scenarios_lists_every_scenario_in_the_reports_order(capsys):
    assert rpp(["scenarios"]) == 0
    names = [line.split()[0] for line in capsys.readouterr().out.splitlines()]
    assert sorted(names) == sorted(p.stem for p in scenario_dir().glob("*.yaml"))
    numbers = [int(re.match(r"exp(\d+)", name)[1]) for name in names if name.startswith("exp")]
    assert len(numbers) >= 28 and numbers == sorted(numbers)       # exp2 before exp10
    assert names.index("exp8_inverse_dynamics_no_gravity") < names.index("exp8b_inverse_dynamics_no_coriolis")
