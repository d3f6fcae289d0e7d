"""Bad inputs, one suite (the hardening issue): what a user can get wrong, and what the
stack says. Every case is refused with one clear message naming what is wrong, before
anything starts (``rpp run``, the harness), at a node's start (one line on stderr), or
live (the old value stays):

1. misspelled parameter names (scenarios, ``--set``, params files, ``--ros-args -p``, live
   sets), with the closest valid name;
2. lists mixing integers and floats (coerced by the nodes' specs; rcl's own refusal of
   ``-p`` reported in one line);
3. changing a trajectory's length live (times and waypoints: one at a time or atomically);
4. the run's duration (one source of truth, > 0);
5. malformed YAML, impossible bag paths, node start-up errors;
6. the ROS domain of ``rpp run`` (ROS_DOMAIN_ID honoured and printed), ``rpp model``
   outside the joint limits;

and, as ros2_controllers tests their parameters: for every declared parameter of every
node, a value of the wrong type and (where bounded) out of range, set live through the
parameter service, is refused with a message naming the parameter, the old value kept.
"""

from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
import rclpy
from rcl_interfaces.srv import SetParameters, SetParametersAtomically
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import String

from rpp_control import cli, harness
from rpp_control.admittance_node import AdmittanceNode
from rpp_control.admittance_node import parameter_specs as admittance_specs
from rpp_control.controller_node import ControllerNode
from rpp_control.controller_node import parameter_specs as controller_specs
from rpp_control.harness import check_run
from rpp_control.scenario import Scenario
from rpp_msgs_py import topics
from rpp_msgs_py.dds import DomainLease, localhost_env
from rpp_msgs_py.params import ParameterTable, ParamSpec, PendingChange, is_pending
from rpp_msgs_py.recorder_node import RecorderNode
from rpp_sim.sim_node import SimNode
from rpp_sim.sim_node import parameter_specs as sim_specs

ROOT = Path(__file__).resolve().parent.parent
SPECS = {"rpp_sim": sim_specs(), "rpp_controller": controller_specs(), "rpp_admittance": admittance_specs()}
RCLPY_OWN = {"use_sim_time", "start_type_description_service"}


def _spin_until(executor, done, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not done():
        executor.spin_once(timeout_sec=0.01)
        assert time.monotonic() < deadline, "timed out"


class Graph:
    """The nodes of a run in one process (shared by the live cases), and a client node
    that sets their parameters through the services ``ros2 param set`` uses."""

    def __init__(self, context, tmp: Path) -> None:
        self.context = context
        self.nodes = {
            "rpp_sim": SimNode(context=context, parameter_overrides=[Parameter("start_paused", value=True)]),
            "rpp_controller": ControllerNode(context=context),
            "rpp_admittance": AdmittanceNode(context=context),
            "rpp_recorder": RecorderNode(context=context, parameter_overrides=[
                Parameter("output", value=str(tmp / "graph.mcap"))]),
        }
        self.client_node = Node("bad_inputs_client", context=context)
        self.executor = SingleThreadedExecutor(context=context)
        for node in (*self.nodes.values(), self.client_node):
            self.executor.add_node(node)
        self._clients: dict = {}

    def _call(self, srv, name, request):
        client = self._clients.get(name) or self._clients.setdefault(name, self.client_node.create_client(srv, name))
        _spin_until(self.executor, client.service_is_ready)
        future = client.call_async(request)
        _spin_until(self.executor, future.done)
        return future.result()

    def set(self, node: str, **values):
        """One SetParameters request (each value applied on its own, as ``ros2 param set/load``)."""
        request = SetParameters.Request(parameters=[Parameter(k, value=v).to_parameter_msg() for k, v in values.items()])
        return list(self._call(SetParameters, f"/{node}/set_parameters", request).results)

    def set_atomically(self, node: str, **values):
        request = SetParametersAtomically.Request(
            parameters=[Parameter(k, value=v).to_parameter_msg() for k, v in values.items()])
        return self._call(SetParametersAtomically, f"/{node}/set_parameters_atomically", request).result

    def close(self) -> None:
        for node in (*self.nodes.values(), self.client_node):
            self.executor.remove_node(node)
            node.destroy_node()
        self.executor.shutdown(timeout_sec=0)


@pytest.fixture(scope="module")
def graph(tmp_path_factory):
    """One set of nodes for every live case (building them per case would cost seconds each)."""
    with DomainLease() as domain_id:
        context = rclpy.context.Context()
        rclpy.init(context=context, domain_id=domain_id)
        g = Graph(context, tmp_path_factory.mktemp("graph"))
        try:
            yield g
        finally:
            g.close()
            context.try_shutdown()


def _value(v):
    return list(v) if isinstance(v, (list, tuple)) or hasattr(v, "tolist") else v


# --- every parameter of every node, set live with a bad value -------------------------
def _wrong_type(spec: ParamSpec):
    return {"float": "fast", "floats": "fast", "int": 1.5, "bool": "yes", "str": 3.0}[spec.kind]


def _out_of_range(spec: ParamSpec):
    if spec.kind == "str":
        return "no_such_choice" if spec.choices else None
    if spec.minimum is None and spec.maximum is None:
        return None
    x = spec.minimum - 1.0 if spec.minimum is not None else spec.maximum + 1.0
    if spec.kind == "int":
        return int(x)
    return [x] * (spec.length or 1) if spec.kind == "floats" else x


LIVE_CASES = [pytest.param(node, spec.name, what, value, id=f"{node}.{spec.name}-{what}")
              for node, specs in SPECS.items() for spec in specs
              for what, value in (("wrong_type", _wrong_type(spec)), ("out_of_range", _out_of_range(spec)))
              if value is not None]


@pytest.mark.parametrize("node, name, what, value", LIVE_CASES)
def test_a_bad_value_set_live_is_refused_naming_the_parameter_and_the_old_value_stays(graph, node, name, what, value):
    target = graph.nodes[node]
    before, in_force = _value(target.get_parameter(name).value), _value(target.params.values[name])
    (res,) = graph.set(node, **{name: value})
    assert not res.successful and name in res.reason, res.reason
    assert _value(target.get_parameter(name).value) == before and _value(target.params.values[name]) == in_force


def test_the_recorders_parameters_are_refused_live_naming_them(graph):
    recorder = graph.nodes["rpp_recorder"]
    for name in sorted(set(recorder._parameters) - RCLPY_OWN):
        before = _value(recorder._parameters[name].value)      # (topics may be unset: no get_parameter)
        wrong = 1.5 if isinstance(before, str) else "fast"
        (res,) = graph.set("rpp_recorder", **{name: wrong})
        assert not res.successful and name in res.reason, (name, res.reason)
        assert _value(recorder._parameters[name].value) == before


# --- 1. unknown names -------------------------------------------------------------------
UNKNOWN = [("rpp_controller", "joint_pd.kpp", "joint_pd.kp", [1.0, 2.0, 3.0]), ("rpp_sim", "dtt", "dt", 0.002),
           ("rpp_admittance", "k_ptt", "k_pt", [1.0]), ("rpp_recorder", "outptu", "output", "x.mcap")]


@pytest.mark.parametrize("node, name, meant, value", UNKNOWN)
def test_an_unknown_name_set_live_is_refused_naming_it_with_the_closest_one(graph, node, name, meant, value):
    (res,) = graph.set(node, **{name: value})
    assert not res.successful
    assert res.reason == f"unknown parameter '{name}' of {node} (did you mean '{meant}'?)"
    assert not graph.nodes[node].has_parameter(name)
    # in one request with a valid value: each is applied on its own, the unknown one refused
    ok = {"rpp_controller": ("state_publish_rate", 50.0), "rpp_sim": ("brake_damping", 6.0),
          "rpp_admittance": ("state_publish_rate", 50.0), "rpp_recorder": None}[node]
    if ok is not None:
        good, bad = graph.set(node, **{ok[0]: ok[1], name: value})
        assert good.successful and not bad.successful and name in bad.reason
        assert not graph.set_atomically(node, **{ok[0]: ok[1] + 1.0, name: value}).successful   # all or nothing
        assert graph.nodes[node].get_parameter(ok[0]).value == ok[1]


@pytest.mark.parametrize("node_class, name, meant", [(ControllerNode, "joint_pd.kpp", "joint_pd.kp"),
                                                     (SimNode, "dtt", "dt"), (AdmittanceNode, "zeta", "zeta_t")])
def test_an_unknown_override_stops_a_node_at_construction(ros_context, node_class, name, meant):
    context, _ = ros_context
    with pytest.raises(ValueError, match=f"unknown parameter '{name}' of .* \\(did you mean '{meant}'\\?\\)"):
        node_class(context=context, parameter_overrides=[Parameter(name, value=1.0)])
    # rclpy's own parameters are not unknown
    node = node_class(context=context, parameter_overrides=[Parameter("use_sim_time", value=False)])
    node.destroy_node()


def test_the_harness_refuses_unknown_names_of_a_scenario_before_anything_is_written(rpp_harness):
    scenario = Scenario.from_mapping({"rpp_controller": {"ros__parameters": {"joint_pd": {"kpp": [1, 2, 3]}}}},
                                     source="mine.yaml")
    with pytest.raises(ValueError, match=r"scenario mine.yaml: unknown parameter 'rpp_controller.joint_pd.kpp' "
                                         r"\(did you mean 'rpp_controller.joint_pd.kp'\?\)"):
        rpp_harness.start(scenario)
    assert not any(rpp_harness.workdir.iterdir())


@pytest.mark.parametrize("override, message", [
    ("rpp_controller.inverse_dynamics.kp=[1, 2]",
     "rpp_controller: inverse_dynamics.kp must have 3 values (or one for all), got 2"),
    ("rpp_sim.q0=[0.0, 0.0]", "rpp_sim: q0 must have 3 values"),
    ("rpp_admittance.k_pt=[1, 2]", "rpp_admittance: k_pt must have 3 values"),
    ("rpp_controller.reference.waypoints=[0, 0, 0, 5, 0, 0, 0, 0, 0]",
     "rpp_controller: reference.waypoints[1] reaches [5.0, 0.0, 0.0], outside the joint limits"),
])
def test_the_harness_refuses_what_a_node_would_exit_on_at_start_up_before_anything_is_written(rpp_harness, override,
                                                                                             message):
    """Values each right by its spec that the node's own builder refuses with the others: the
    run is refused up front, in the node's words, instead of a node exiting once started."""
    name = "exp16a_admittance_soft_wall" if "admittance" in override else "exp6_inverse_dynamics_quintic"
    with pytest.raises(ValueError, match=re.escape(f"scenario '{name}': {message}")):
        rpp_harness.start(Scenario.load(name).with_overrides([override]))
    assert not any(rpp_harness.workdir.iterdir())


# --- 2. mixed integer/float lists -------------------------------------------------------------
MIXED = ["rpp_controller.inverse_dynamics.kp=[600, 380.5, 250]",
         "rpp_controller.reference.waypoints=[0, 0, 0, 0.3, -0.1, 0.1, 0.1, -0.05, 0]"]


def test_mixed_lists_are_coerced_by_the_specs_before_the_params_file_is_written(tmp_path):
    scenario, duration = check_run(Scenario.load("exp6_inverse_dynamics_quintic").with_overrides(MIXED))
    kp = scenario.node_parameters("rpp_controller")["inverse_dynamics.kp"]
    assert kp == [600.0, 380.5, 250.0] and all(isinstance(x, float) for x in kp)
    harness._params_file(scenario, duration, tmp_path / "p.yaml", True, tmp_path / "b.mcap")
    assert "- 0.0\n" in (tmp_path / "p.yaml").read_text()      # rcl's parser wants one type per list


@pytest.mark.parametrize("processes", [False, True], ids=["in_process", "processes"])
def test_mixed_lists_run_in_process_and_as_processes(rpp_harness, processes):
    result = rpp_harness.run(Scenario.load("exp6_inverse_dynamics_quintic").with_overrides(MIXED), duration=0.05,
                             processes=processes)
    assert result.status["status"] == "done" and result.steps == 50


# --- 3. a trajectory's length, live -------------------------------------------------------------
class _ToyNode(Node):
    """Two parameters that must match in length (as reference.times and reference.waypoints)."""

    def __init__(self, context) -> None:
        super().__init__("toy_trajectory", context=context)
        specs = [ParamSpec("times", "floats", [0.0, 1.0]), ParamSpec("rows", "floats", [0.0, 1.0]),
                 ParamSpec("gain", "float", 1.0, minimum=0.0), ParamSpec("check", "bool", True)]
        self.params = ParameterTable(self, specs, self._build)

    @staticmethod
    def _build(v):
        if v["check"] and len(v["times"]) != len(v["rows"]):
            raise PendingChange(f"rows must have {len(v['times'])} values, got {len(v['rows'])}", ("times", "rows"))
        return dict(v)


def test_values_that_must_match_can_be_changed_one_at_a_time_or_atomically(ros_context):
    context, _ = ros_context
    toy = _ToyNode(context)
    table = toy.params
    # one at a time (the ~/set_parameters service, ros2 param load): the first is staged
    assert toy.set_parameters([Parameter("times", value=[0.0, 1.0, 2.0])])[0].successful
    assert table.config["times"] == [0.0, 1.0] and table.staged == {"times": [0.0, 1.0, 2.0]}
    assert isinstance(table.pending, PendingChange)
    assert _value(toy.get_parameter("times").value) == [0.0, 1.0, 2.0]      # what the node was told
    # another change meanwhile is put in force at once, the staged one still waits
    assert toy.set_parameters([Parameter("gain", value=2.0)])[0].successful
    assert table.config["gain"] == 2.0 and table.config["times"] == [0.0, 1.0] and table.staged
    # the matching value completes it
    assert toy.set_parameters([Parameter("rows", value=[0.0, 1.0, 2.0])])[0].successful
    assert table.config["times"] == table.config["rows"] == [0.0, 1.0, 2.0] and not table.staged
    assert table.pending is None
    # atomically: validated as a whole
    assert toy.set_parameters_atomically([Parameter("times", value=[0.0, 1.0]), Parameter("rows", value=[5.0, 6.0])])\
        .successful
    assert table.config["rows"] == [5.0, 6.0] and not table.staged
    # a mismatch the change does not take part in is refused (nothing to wait for)
    assert toy.set_parameters_atomically([Parameter("check", value=False), Parameter("times", value=[0.0])]).successful
    res = toy.set_parameters([Parameter("check", value=True)])[0]
    assert not res.successful and "rows must have 1 values" in res.reason and table.config["check"] is False
    # other errors stay errors
    res = toy.set_parameters([Parameter("gain", value=-1.0)])[0]
    assert not res.successful and "parameter 'gain'" in res.reason
    toy.destroy_node()


def test_a_length_mismatch_of_times_and_waypoints_is_a_change_to_wait_for():
    from rpp_control.trajectory import ValuesOutOfStep, make_reference

    with pytest.raises(ValuesOutOfStep) as info:
        make_reference({"type": "cubic", "times": [0.0, 1.0, 2.0], "waypoints": [0.0] * 6}, 3)
    assert info.value.names == ("reference.times", "reference.waypoints") and is_pending(info.value)
    with pytest.raises(ValueError) as bad:            # not a whole number of rows: plainly wrong
        make_reference({"type": "cubic", "times": [0.0, 1.0], "waypoints": [0.0] * 5}, 3)
    assert not is_pending(bad.value)


def test_a_trajectory_changes_length_live_however_it_is_set(ros_context):
    """ros2 param load sends every parameter of its file in one SetParameters request, which
    rclpy applies one parameter at a time; set_parameters_atomically applies them together."""
    context, _ = ros_context
    ctrl = ControllerNode(context=context, parameter_overrides=[
        Parameter("reference.type", value="cubic"), Parameter("reference.times", value=[0.0, 1.0]),
        Parameter("reference.waypoints", value=[0.0, 0.0, 0.0, 0.3, -0.1, 0.1])])
    client = Node("trajectory_client", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(ctrl)
    executor.add_node(client)

    def call(srv, service, **values):
        cli_ = client.create_client(srv, f"/rpp_controller/{service}")
        _spin_until(executor, cli_.service_is_ready)
        future = cli_.call_async(srv.Request(parameters=[Parameter(k, value=v).to_parameter_msg()
                                                         for k, v in values.items()]))
        _spin_until(executor, future.done)
        client.destroy_client(cli_)
        return future.result()

    def times():
        return ctrl.params.config.reference.times.tolist()

    three = [0.0, 0.0, 0.0, 0.3, -0.1, 0.1, 0.1, -0.05, 0.0]
    try:
        # one request, one parameter at a time, in either order
        res = call(SetParameters, "set_parameters", **{"reference.times": [0.0, 1.0, 2.0], "reference.waypoints": three})
        assert all(r.successful for r in res.results) and times() == [0.0, 1.0, 2.0] and not ctrl.params.staged
        res = call(SetParameters, "set_parameters", **{"reference.waypoints": three[:6], "reference.times": [0.0, 2.0]})
        assert all(r.successful for r in res.results) and times() == [0.0, 2.0]
        # atomically
        res = call(SetParametersAtomically, "set_parameters_atomically",
                   **{"reference.times": [0.0, 1.0, 3.0], "reference.waypoints": three})
        assert res.result.successful and times() == [0.0, 1.0, 3.0]
        # half a change: accepted, the old trajectory stays in force until the matching value
        (res,) = call(SetParameters, "set_parameters", **{"reference.times": [0.0, 1.0]}).results
        assert res.successful and times() == [0.0, 1.0, 3.0] and set(ctrl.params.staged) == {"reference.times"}
        (res,) = call(SetParameters, "set_parameters", **{"inverse_dynamics.kp": [500.0, 380.0, 250.0]}).results
        assert res.successful and ctrl.params.values["inverse_dynamics.kp"] == [500.0, 380.0, 250.0]
        (res,) = call(SetParameters, "set_parameters", **{"reference.waypoints": three[:6]}).results
        assert res.successful and times() == [0.0, 1.0] and not ctrl.params.staged
        # a bad waypoint is still refused, whatever the length
        (res,) = call(SetParameters, "set_parameters", **{"reference.waypoints": [0.0, 0.0, 0.0, 0.3, -0.1, 0.9]}).results
        assert not res.successful and "outside the joint limits" in res.reason
    finally:
        for node in (ctrl, client):
            executor.remove_node(node)
            node.destroy_node()
        executor.shutdown(timeout_sec=0)


# --- 4. duration ---------------------------------------------------------------------
def test_the_duration_is_the_scenarios_alone_and_positive(rpp_harness):
    for bad in (0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="duration must be"):
            rpp_harness.start(Scenario.load("exp1_joint_pd_step"), duration=bad)
    with pytest.raises(ValueError, match="rpp_sim.duration cannot be set by a scenario: .*set duration"):
        Scenario.from_mapping({"rpp_sim": {"ros__parameters": {"duration": 0.0}}})
    assert not any(rpp_harness.workdir.iterdir())
    result = rpp_harness.run(Scenario.load("exp1_joint_pd_step").with_overrides(["duration=0.03"]))
    assert result.steps == 30


# --- 1, 2, 4, 5, 6 through the rpp command ----------------------------------------------
def _scenario_file(tmp_path: Path, name: str, text: str) -> str:
    path = tmp_path / "scenarios" / f"{name}.yaml"
    path.parent.mkdir(exist_ok=True)
    path.write_text(text)
    return str(path)


CLI_CASES = [
    (["--set", "rpp_controller.joint_pd.kpp=[1,2,3]"],
     "override 'rpp_controller.joint_pd.kpp=[1,2,3]': unknown parameter 'rpp_controller.joint_pd.kpp' "
     "(did you mean 'rpp_controller.joint_pd.kp'?)"),
    (["--set", "rpp_sim.dtt=0.002"], "unknown parameter 'rpp_sim.dtt' (did you mean 'rpp_sim.dt'?)"),
    (["--set", "rpp_controler.joint_pd.kp=[1,2,3]"], "did you mean 'rpp_controller'?"),
    (["SCENARIO:unknown", ], "unknown parameter 'rpp_sim.dtt' (did you mean 'rpp_sim.dt'?)"),
    (["--set", "rpp_controller.joint_pd.kp=[0, x, 1]"], "parameter 'rpp_controller.joint_pd.kp': expected a number"),
    (["--set", "rpp_controller.controller=pid"], "parameter 'rpp_controller.controller': must be one of"),
    (["--set", "rpp_controller.joint_pd.kp=[1,2]"],
     "scenario 'exp1_joint_pd_step': rpp_controller: joint_pd.kp must have 3 values (or one for all), got 2"),
    (["--duration", "0.2", "--set", "rpp_sim.duration=0"], "rpp_sim.duration cannot be set by a scenario"),
    (["--set", "duration=0"], "duration must be a finite number of seconds > 0, got 0"),
    (["--duration", "0"], "duration must be a finite number of seconds > 0"),
    (["--duration", "-2"], "duration must be a finite number of seconds > 0"),
    (["--duration", "nan"], "duration must be a finite number of seconds > 0"),
    (["SCENARIO:zero_duration"], "duration must be a finite number of seconds > 0, got 0"),
    (["SCENARIO:sim_duration"], "rpp_sim.duration cannot be set by a scenario"),
    (["--set", "rpp_controller.joint_pd.kp=[1,2"], "invalid YAML at line 1"),
    (["--set", "kp=[1,2"], "the key must be duration or <node>.<param>"),
    (["SCENARIO:broken"], "broken.yaml: invalid YAML at line 4, column 16"),
    (["SCENARIO:a_list"], "a scenario is a mapping"),
    (["--bag", "BAG:some_file/x.mcap"], "some_file is not a directory"),
    (["--bag", "BAG:."], "is a directory: give a file name"),
    (["--domain-id", "300"], "--domain-id must be in 0..232"),
    (["ENV:ROS_DOMAIN_ID=abc"], "ROS_DOMAIN_ID must be an integer"),
]
SCENARIO_FILES = {
    "unknown": "rpp_sim:\n  ros__parameters:\n    dtt: 0.002\n",
    "zero_duration": "duration: 0\n",
    "sim_duration": "rpp_sim:\n  ros__parameters:\n    duration: 2.0\n",
    "broken": "rpp_controller:\n  ros__parameters:\n    joint_pd.kp: [1, 2\n    joint_pd.kd: [1, 2]\n",
    "a_list": "- rpp_sim\n",
}


@pytest.mark.parametrize("argv, message", CLI_CASES, ids=[" ".join(a) for a, _ in CLI_CASES])
def test_rpp_run_refuses_bad_input_in_one_line_before_anything_starts(tmp_path, monkeypatch, capsys, argv, message):
    monkeypatch.chdir(tmp_path)               # the default bag, runs/<name>.mcap, would land here
    monkeypatch.delenv("ROS_DOMAIN_ID", raising=False)
    (tmp_path / "some_file").write_text("not a directory")
    started = []
    monkeypatch.setattr(harness, "Harness", lambda *a, **k: started.append(1) or pytest.fail("a harness started"))
    args = ["run"]
    for a in argv:
        if a.startswith("SCENARIO:"):
            args.append(_scenario_file(tmp_path, a[9:], SCENARIO_FILES[a[9:]]))
        elif a.startswith("BAG:"):
            args.append(str(tmp_path / a[4:]))
        elif a.startswith("ENV:"):
            monkeypatch.setenv(*a[4:].split("=", 1))
        else:
            args.append(a)
    code = cli.main(args)
    out, err = capsys.readouterr()
    assert code == 2 and not started and out == ""
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("rpp: error: ") and message in lines[0], err
    expected = {"some_file", "scenarios"} if "SCENARIO" in str(argv) else {"some_file"}
    assert {p.name for p in tmp_path.iterdir()} == expected         # no bag, no params file, no runs/


def test_rpp_model_warns_outside_the_joint_limits(capsys):
    assert cli.main(["model", "--q", "0.1", "0.5", "0.0"]) == 0
    out, err = capsys.readouterr()
    assert "B(q)" in out
    assert err.startswith("rpp: warning: q is outside the joint limits (d2 = 0.5 not in [-0.4, 0])")
    assert cli.main(["model", "--q", "0.1", "-0.1", "0.1"]) == 0 and capsys.readouterr().err == ""


# --- 6. the ROS domain of rpp run ---------------------------------------------------------
def test_rpp_run_uses_ros_domain_id_so_another_terminal_can_watch(ros_context, tmp_path):
    """The test is the other terminal: on the domain it gives rpp run, it sees rpp_sim's status."""
    context, domain_id = ros_context
    env = localhost_env(domain_id)            # ROS_DOMAIN_ID = the test's domain
    # long enough (a few wall seconds) for discovery between the processes under load
    proc = subprocess.Popen([sys.executable, "-m", "rpp_control.cli", "run", "--in-process", "--duration", "15",
                             "--bag", str(tmp_path / "run.mcap")], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    watcher = Node("other_terminal", context=context)
    seen = []
    watcher.create_subscription(String, topics.SIM_STATUS, lambda m: seen.append(m.data), topics.LATCHED_QOS)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(watcher)
    try:
        deadline = time.monotonic() + 90
        while not seen and proc.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        output = proc.communicate(timeout=90)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
        executor.remove_node(watcher)
        watcher.destroy_node()
        executor.shutdown(timeout_sec=0)
    assert proc.returncode == 0, output[-2000:]
    assert f"on ROS domain {domain_id} (yours" in output
    assert seen, "the run was not seen on the domain it was given"


def test_a_domain_id_asked_for_is_taken_as_given():
    with DomainLease() as leased:
        lease = DomainLease()
        assert lease.acquire(leased) == leased and not lease.exclusive      # held by us: shared
        lease.release()
    free = DomainLease()
    assert free.acquire(231) == 231 and free.exclusive
    free.release()
    with pytest.raises(ValueError, match="must be in 0..232"):
        DomainLease().acquire(233)


# --- 5. node start-up errors: one line ------------------------------------------------------
STARTUP = {
    "unknown_p": ("rpp_control.controller_node", ["-p", "joint_pd.kpp:=[1.0,2.0,3.0]"],
                  "unknown parameter 'joint_pd.kpp' of rpp_controller (did you mean 'joint_pd.kp'?)"),
    "unknown_sim": ("rpp_sim.sim_node", ["-p", "dtt:=0.002"], "unknown parameter 'dtt' of rpp_sim (did you mean 'dt'?)"),
    "unknown_admittance": ("rpp_control.admittance_node", ["-p", "k_ptt:=[1.0]"],
                           "unknown parameter 'k_ptt' of rpp_admittance (did you mean 'k_pt'?)"),
    "unknown_recorder": ("rpp_msgs_py.recorder_node", ["-p", "outptu:=x.mcap"],
                         "unknown parameter 'outptu' of rpp_recorder (did you mean 'output'?)"),
    "unknown_params_file": ("rpp_control.controller_node", ["--params-file", "PARAMS:unknown"],
                            "unknown parameter 'joint_pd.kpp' of rpp_controller (did you mean 'joint_pd.kp'?)"),
    "mixed_p": ("rpp_control.controller_node", ["-p", "joint_pd.kp:=[0, 0.5, 1]"],
                "--ros-args -p joint_pd.kp: Couldn't parse parameter override rule"),
    "mixed_params_file": ("rpp_control.controller_node", ["--params-file", "PARAMS:mixed"],
                          "Sequence should be of same type"),
    "out_of_range": ("rpp_control.controller_node", ["-p", "state_publish_rate:=-1.0"],
                     "rpp_controller: parameter 'state_publish_rate': must be >= 0.0, got -1.0"),
    "wrong_size": ("rpp_control.controller_node", ["-p", "joint_pd.kp:=[1.0,2.0]"],
                   "rpp_controller: joint_pd.kp must have 3 values"),
    "wrong_type": ("rpp_sim.sim_node", ["-p", "wall.enabled:=maybe"],
                   "rpp_sim: parameter 'wall.enabled': expected true or false, got 'maybe'"),
}
PARAMS_FILES = {"unknown": "rpp_controller:\n  ros__parameters:\n    joint_pd:\n      kpp: [1.0, 2.0, 3.0]\n",
                "mixed": "rpp_controller:\n  ros__parameters:\n    joint_pd.kp: [0, 0.5, 1]\n"}


@pytest.fixture(scope="module")
def startup_runs(tmp_path_factory):
    """Every start-up case at once, each node a process of its own (a few seconds in all)."""
    tmp = tmp_path_factory.mktemp("startup")
    for name, text in PARAMS_FILES.items():
        (tmp / f"{name}.yaml").write_text(text)
    out = {}
    with DomainLease() as domain_id:
        context = rclpy.context.Context()
        rclpy.init(context=context, domain_id=domain_id)
        try:
            RecorderNode(context=context, parameter_overrides=[Parameter("outptu", value="x.mcap"),
                                                               Parameter("output", value=str(tmp / "r.mcap"))])
            out["unknown_recorder"] = (None, "rpp_recorder took an unknown parameter")   # it would run until stopped
        except ValueError:
            pass
        finally:
            context.try_shutdown()
        procs = {}
        for case, (module, args, _) in STARTUP.items():
            if case in out:
                continue
            args = [str(tmp / f"{a[7:]}.yaml") if a.startswith("PARAMS:") else a for a in args]
            procs[case] = subprocess.Popen([sys.executable, "-m", module, "--ros-args", *args], cwd=tmp,
                                           env=localhost_env(domain_id), stdout=subprocess.PIPE,
                                           stderr=subprocess.PIPE, text=True)
        for case, proc in procs.items():
            try:
                stdout, stderr = proc.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                stdout, stderr = proc.communicate()
                out[case] = (None, stdout + stderr)
                continue
            out[case] = (proc.returncode, stdout + stderr)
    return out


@pytest.mark.parametrize("case", list(STARTUP))
def test_a_node_with_a_bad_start_up_parameter_exits_with_one_line(startup_runs, case):
    code, output = startup_runs[case]
    message = STARTUP[case][2]
    ours = [line for line in output.splitlines() if "[rcl]: Failed to parse global arguments" not in line]
    assert code == 1 and "Traceback" not in output, output
    assert len(ours) == 1 and ": error: " in ours[0] and message in ours[0], output
