"""The package builds with colcon and runs from its install tree the way ``ros2 run`` runs it.

colcon (colcon-core + colcon-ros from PyPI) builds the repository into a temporary
directory (build, install and log bases all outside the repository). The test then
checks the install tree an ament workspace needs (the ament index marker, package.xml,
the configs and scenarios, the four executables in ``lib/rpp_control``), takes the
environment from the install's own ``local_setup.sh`` (so ``PYTHONPATH`` puts the
installed copy first while the venv's packages stay importable), finds the package
prefix through ``AMENT_PREFIX_PATH`` with ament_index_python as ros2run does, and
starts the installed executables: ``rpp model`` prints the report's H_e^0, and
``rpp_sim`` + ``rpp_controller`` + ``rpp_recorder`` run a lockstep run of a given duration in
a leased, localhost-only ROS domain, the simulator exiting 0 after the expected number of steps
and the bag holding every state.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from rpp_msgs_py.dds import PROFILES_VARIABLE, DomainLease, configure_middleware, localhost_env

REPO = Path(__file__).resolve().parent.parent
PACKAGE = "rpp_control"
EXECUTABLES = ("rpp_sim", "rpp_controller", "rpp_admittance", "rpp_recorder", "rpp_replay", "rpp")
#: H_e^0 translation at q = (0.1, -0.1, 0.1) (theta1 rad, d2 m, d3 m), report HW1.
Q_MODEL = (0.1, -0.1, 0.1)
P_0E_EXPECTED = np.array([0.646753, 0.0648917, 0.36])
RUN_DURATION_S = 0.5
RUN_DT_S = 1e-3            # rpp_sim's default dt
COLCON_TIMEOUT_S = 120.0
RUN_TIMEOUT_S = 40.0
WORKSPACE_DIRS = ("build", "install", "log")


def _run(cmd: list[str], env: dict[str, str], timeout: float, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """Run ``cmd`` to completion, capturing its text output."""
    return subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True, timeout=timeout)


def setup_environment(install_base: Path, base: dict[str, str]) -> dict[str, str]:
    """The environment after sourcing ``<install_base>/local_setup.sh`` in ``base``,
    as a user of the workspace would have it."""
    out = subprocess.run(["sh", "-c", '. "$1/local_setup.sh" && env -0', "sh", str(install_base)], env=base,
                         capture_output=True, text=True, timeout=30, check=True)
    env = {}
    for item in out.stdout.split("\0"):
        key, sep, value = item.partition("=")
        if sep:
            env[key] = value
    return env


def package_prefix(package: str, env: dict[str, str]) -> Path:
    """The prefix ros2run would use: ament_index_python's lookup over AMENT_PREFIX_PATH."""
    from ament_index_python.packages import get_package_prefix

    saved = os.environ.get("AMENT_PREFIX_PATH")
    os.environ["AMENT_PREFIX_PATH"] = env["AMENT_PREFIX_PATH"]
    try:
        return Path(get_package_prefix(package))
    finally:
        if saved is None:
            os.environ.pop("AMENT_PREFIX_PATH", None)
        else:
            os.environ["AMENT_PREFIX_PATH"] = saved


def executable(prefix: Path, name: str) -> Path:
    """``<prefix>/lib/<package>/<name>``, where ``ros2 run rpp_control <name>`` looks."""
    return prefix / "lib" / PACKAGE / name


class Workspace:
    """A colcon build of the repository in a temporary directory."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.build_base, self.install_base, self.log_base = root / "build", root / "install", root / "log"
        self.build_output = ""
        self.build_seconds = 0.0
        self.env: dict[str, str] = {}
        self.prefix = Path()

    def build(self) -> subprocess.CompletedProcess:
        """``colcon build`` of the repository with every base (build, install, log) here."""
        env = dict(os.environ, COLCON_LOG_PATH=str(self.log_base))
        cmd = [sys.executable, "-m", "colcon", "--log-base", str(self.log_base), "build",
               "--base-paths", str(REPO), "--build-base", str(self.build_base),
               "--install-base", str(self.install_base), "--event-handlers", "console_direct+"]
        started = time.monotonic()
        done = _run(cmd, env, COLCON_TIMEOUT_S, cwd=self.root)
        self.build_seconds = time.monotonic() - started
        self.build_output = done.stdout + done.stderr
        return done


@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Workspace]:
    """The repository built by colcon; the repository itself gains no build/install/log."""
    before = {name for name in WORKSPACE_DIRS if (REPO / name).exists()}
    ws = Workspace(tmp_path_factory.mktemp("colcon_ws"))
    done = ws.build()
    assert done.returncode == 0, f"colcon build failed ({done.returncode}):\n{ws.build_output[-6000:]}"
    ws.env = setup_environment(ws.install_base, dict(os.environ))
    ws.prefix = package_prefix(PACKAGE, ws.env)
    after = {name for name in WORKSPACE_DIRS if (REPO / name).exists()}
    assert after == before, f"the build wrote {sorted(after - before)} into the repository {REPO}"
    yield ws


def test_build_finishes_in_time(workspace: Workspace) -> None:
    assert "Finished <<< rpp_control" in workspace.build_output
    assert workspace.build_seconds < 60.0, f"colcon build took {workspace.build_seconds:.1f} s"


def test_ament_prefix_is_the_install_tree(workspace: Workspace) -> None:
    """AMENT_PREFIX_PATH (from local_setup.sh) leads to the fresh install, not elsewhere."""
    assert workspace.prefix.is_relative_to(workspace.install_base), workspace.prefix
    marker = workspace.prefix / "share" / "ament_index" / "resource_index" / "packages" / PACKAGE
    assert marker.is_file()


def test_install_tree_has_package_xml_configs_and_scenarios(workspace: Workspace) -> None:
    share = workspace.prefix / "share" / PACKAGE
    manifest = ET.parse(share / "package.xml").getroot()
    assert manifest.findtext("name") == PACKAGE
    assert manifest.find("export").findtext("build_type") == "ament_python"
    for name in ("robot.yaml", "rpp.urdf"):
        installed = share / "config" / name
        assert installed.read_bytes() == (REPO / "config" / name).read_bytes(), f"{installed} differs from the source"
    source_scenarios = sorted(p.name for p in (REPO / "config" / "scenarios").glob("*.yaml"))
    installed_scenarios = sorted(p.name for p in (share / "config" / "scenarios").glob("*.yaml"))
    assert len(source_scenarios) >= 1
    assert installed_scenarios == source_scenarios


@pytest.mark.parametrize("name", EXECUTABLES)
def test_executables_are_where_ros2_run_looks(workspace: Workspace, name: str) -> None:
    path = executable(workspace.prefix, name)
    assert path.is_file(), f"missing {path}"
    assert os.access(path, os.X_OK), f"{path} is not executable"


def test_installed_python_packages_come_first(workspace: Workspace) -> None:
    """The setup environment imports the installed copy and reads the installed configs,
    while the venv's third-party packages (rclpy, pinocchio) stay importable."""
    site = workspace.prefix / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"
    assert workspace.env["PYTHONPATH"].split(os.pathsep)[0] == str(site)
    probe = ("import json, rclpy, pinocchio, rpp_control, rpp_sim, rpp_msgs_py\n"
             "from rpp_sim.description import config_dir\n"
             "print(json.dumps({'modules': [m.__file__ for m in (rpp_control, rpp_sim, rpp_msgs_py)],"
             " 'config_dir': str(config_dir())}))")
    done = _run([sys.executable, "-c", probe], workspace.env, 60, cwd=workspace.root)
    assert done.returncode == 0, done.stderr
    found = json.loads(done.stdout.strip().splitlines()[-1])
    for module_file in found["modules"]:
        assert Path(module_file).is_relative_to(site), f"imported {module_file}, not the installed copy in {site}"
    assert Path(found["config_dir"]) == workspace.prefix / "share" / PACKAGE / "config"


def _h_e0_translation(output: str) -> np.ndarray:
    """The p column of the 'H_e^0' table that ``rpp model`` prints (rows x, y, z)."""
    lines = output.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("H_e^0"))
    values = {}
    for line in lines[start + 1:start + 7]:
        parts = line.split()
        if parts and parts[0] in ("x", "y", "z") and len(parts) == 5:
            values[parts[0]] = float(parts[4])
    return np.array([values["x"], values["y"], values["z"]])


def test_rpp_model_prints_h_e0(workspace: Workspace) -> None:
    """``lib/rpp_control/rpp model`` (the installed entry point, verbose imports on) loads
    the installed modules and prints the report's H_e^0 translation; the source tree's
    model agrees."""
    from rpp_sim.model import RppModel

    env = dict(workspace.env, PYTHONVERBOSE="1")
    cmd = [str(executable(workspace.prefix, "rpp")), "model", "--q", *(str(v) for v in Q_MODEL)]
    done = _run(cmd, env, 60, cwd=workspace.root)
    assert done.returncode == 0, done.stderr[-3000:]
    loaded = re.findall(r"code object from '?([^'\s]*/rpp_control/(?:__pycache__/)?cli\.(?:py|cpython-\d+\.pyc))",
                        done.stderr)
    assert loaded, "the verbose import log does not show rpp_control/cli.py being loaded"
    assert all(Path(p).is_relative_to(workspace.prefix) for p in loaded), loaded
    p_0e = _h_e0_translation(done.stdout)
    np.testing.assert_allclose(p_0e, P_0E_EXPECTED, atol=5e-6)
    np.testing.assert_allclose(p_0e, RppModel.from_yaml().fk(np.array(Q_MODEL), "0")[:3, 3], atol=5e-6)


def _stop(proc: subprocess.Popen) -> int:
    """SIGINT (as Ctrl-C after ros2 run), SIGKILL after 10 s; the exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        return proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def test_installed_nodes_run_lockstep_and_record(workspace: Workspace) -> None:
    """``rpp_sim`` (``-p duration``, ``-p exit_on_done:=true``), ``rpp_controller`` and
    ``rpp_recorder``, started from ``lib/rpp_control`` in a leased localhost-only domain:
    the simulator reports "done" after duration/dt steps with no dropped command and exits
    0, and the recorder's bag holds every state (duration/dt + 1). The nodes find their
    installed Fast DDS profile themselves (the variable is not passed)."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    from rpp_msgs_py import topics

    configure_middleware()
    expected_steps = int(round(RUN_DURATION_S / RUN_DT_S))
    statuses: list[dict] = []
    with DomainLease() as domain_id:
        env = localhost_env(domain_id, base=workspace.env)
        env.pop(PROFILES_VARIABLE)   # each installed node sets it to the profile installed with it
        context = rclpy.context.Context()
        rclpy.init(context=context, domain_id=domain_id)
        node = rclpy.create_node("test_colcon_probe", context=context)
        node.create_subscription(String, topics.SIM_STATUS, lambda m: statuses.append(json.loads(m.data)),
                                 topics.LATCHED_QOS)
        # A third reader of /joint_states (min_subscribers:=3): the simulator starts only once
        # this probe is matched, so a short run cannot end before the probe hears its status.
        node.create_subscription(JointState, topics.JOINT_STATES, lambda m: None, topics.STREAM_QOS)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        bag = workspace.root / "installed_run.mcap"
        recorder = subprocess.Popen([str(executable(workspace.prefix, "rpp_recorder")), "--ros-args",
                                     "-p", f"output:={bag}", "-p", f"topics:=[{topics.JOINT_STATES}]"],
                                    env=env, cwd=workspace.root, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                    text=True)
        sim = subprocess.Popen([str(executable(workspace.prefix, "rpp_sim")), "--ros-args",
                                "-p", f"duration:={RUN_DURATION_S}", "-p", "exit_on_done:=true",
                                "-p", "command_timeout:=60.0", "-p", "min_subscribers:=3"],
                               env=env, cwd=workspace.root, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        controller = subprocess.Popen([str(executable(workspace.prefix, "rpp_controller"))], env=env,
                                      cwd=workspace.root, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            deadline = time.monotonic() + RUN_TIMEOUT_S
            while sim.poll() is None or not any(s["status"] in ("done", "failed") for s in statuses):
                executor.spin_once(timeout_sec=0.05)
                if time.monotonic() > deadline:
                    break
            sim_code = sim.wait(timeout=10) if sim.poll() is None else sim.returncode
        finally:
            if sim.poll() is None:
                _stop(sim)
            controller_code = _stop(controller)
            recorder_code = _stop(recorder)
            executor.shutdown(timeout_sec=0)
            node.destroy_node()
            context.try_shutdown()
        sim_log = sim.stdout.read()
        controller_log = controller.stdout.read()
    final = next((s for s in statuses if s["status"] in ("done", "failed")), None)
    assert final is not None, f"no final status within {RUN_TIMEOUT_S} s; seen {statuses}\nsim:\n{sim_log[-3000:]}"
    assert final["status"] == "done", final
    assert final["steps"] == expected_steps
    assert final["t"] == pytest.approx(expected_steps * RUN_DT_S, abs=1e-9)
    assert final["dropped_commands"] == 0
    assert recorder_code == 0
    from rpp_msgs_py.bag_reader import read_bag
    # every state, t = 0 ... duration (N steps, N + 1 states): the installed recorder missed nothing
    assert len(read_bag(bag)[topics.JOINT_STATES]) == expected_steps + 1
    assert f"run done after {expected_steps} steps" in sim_log
    assert sim_code == 0, sim_log[-3000:]
    assert controller_code == 0, controller_log[-3000:]
    assert len(list(workspace.prefix.rglob("rpp_msgs_py/fastdds_profiles.xml"))) == 1
    assert "XMLPARSER" not in sim_log + controller_log     # found and accepted by Fast DDS
