"""The README's "Adding a control law" example runs as written, and its claim holds: the law
registered in LAWS runs through the nodes' code path (offline here, bit for bit the DDS loop:
test_sweep.py) to the same numbers as the example's own loop."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from rpp_control.laws import LAWS
from rpp_control.offline import run_offline
from rpp_control.scenario import Scenario

README = Path(__file__).resolve().parents[1] / "README.md"


def _example() -> dict:
    """The namespace left by the Python block of the README's "Adding a control law" section."""
    section = README.read_text(encoding="utf-8").split("## Adding a control law\n", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, re.S)
    assert len(blocks) == 1, "the section has one Python block"
    namespace: dict = {"__name__": "readme_example"}
    exec(compile(blocks[0], f"{README.name}: Adding a control law", "exec"), namespace)   # its asserts run here
    return namespace


def test_the_readme_law_example_runs_and_the_integral_removes_the_gravity_offset():
    example = _example()
    offset, removed = example["final_error"](ki=0.0), example["final_error"](ki=2000.0)
    assert offset[0] > 0.01 and removed.max() < 1e-9


def test_the_readme_law_registered_runs_through_the_nodes_code_to_the_same_bits(monkeypatch):
    example = _example()
    law = example["JointPID"]()
    monkeypatch.setitem(LAWS, law.name, law)
    scenario = Scenario.load("exp1_joint_pd_step").with_overrides(["rpp_controller.controller=joint_pid"])
    result = run_offline(scenario)
    assert result.status["status"] == "done" and result.steps == 4000
    assert np.array_equal(np.abs(result.error[-1]), example["final_error"](ki=2000.0, seconds=4.0))
