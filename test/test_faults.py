"""The fault suite: ``rpp run`` stopped by SIGINT, SIGTERM or SIGKILL, and each node of
the run stopped by a signal, in lockstep and real time. Whatever stops it: no process
is left running, no temporary file is left behind, the bag is readable (or, when the
recorder itself was killed, ``rpp bag recover`` completes it), and ``rpp run`` exits with
the conventional code and one clear message: 128 + the signal when it was signalled
itself, 1 naming the node and how it ended when a node was. (Issue 11, "Stopping a run".)"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rpp_msgs_py.bag_reader import read_bag
from rpp_msgs_py.dds import DomainLease, localhost_env

RPP = Path(sys.executable).with_name("rpp")
SCENARIO = "exp6_inverse_dynamics_quintic"
#: The node processes of a run, by the module each runs.
MODULES = {"rpp_sim": "rpp_sim.sim_node", "rpp_controller": "rpp_control.controller_node",
           "rpp_recorder": "rpp_msgs_py.recorder_node"}


def _children(pid: int) -> dict[str, int]:
    """The node processes ``rpp run`` started: {node name: pid}."""
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True)
    found = {}
    for child in (int(p) for p in out.stdout.split()):
        try:
            argv = Path(f"/proc/{child}/cmdline").read_bytes().split(b"\0")
        except FileNotFoundError:
            continue
        module = argv[2].decode() if len(argv) > 2 else ""
        found.update({name: child for name, m in MODULES.items() if m == module})
    return found


class _Run:
    """``rpp run`` of a long scenario in the background, as a script or supervisor starts it
    (its own session; SIGINT ignored when asked, as a shell does for background jobs)."""

    def __init__(self, tmp_path: Path, domain: int, mode: str = "lockstep", ignore_sigint: bool = False) -> None:
        self.tmp_path, self.bag = tmp_path, tmp_path / "run.mcap"
        env = {**localhost_env(domain), "ROS_DOMAIN_ID": str(domain), "TMPDIR": str(tmp_path)}

        def ignore() -> None:
            signal.signal(signal.SIGINT, signal.SIG_IGN)

        self.proc = subprocess.Popen(
            [str(RPP), "run", SCENARIO, "--duration", "60", "--bag", str(self.bag), "--set", f"rpp_sim.mode={mode}"],
            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL,
            start_new_session=True, preexec_fn=ignore if ignore_sigint else None)
        deadline = time.monotonic() + 90
        while (not self.bag.exists() or self.bag.stat().st_size < 100_000) and time.monotonic() < deadline:
            time.sleep(0.2)                           # recording: some hundreds of steps in
        self.nodes = _children(self.proc.pid)
        assert sorted(self.nodes) == sorted(MODULES), self.nodes

    def finish(self, timeout: float = 60) -> tuple[int, str]:
        """Wait for ``rpp run`` to end; (exit code, stderr)."""
        try:
            _, err = self.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            _, err = self.proc.communicate()
            raise AssertionError(f"rpp run did not end within {timeout} s: {err[-2000:]}") from None
        return self.proc.returncode, err

    def survivors(self, within_s: float = 30.0) -> list[str]:
        """The node processes still running after ``within_s`` s at most."""
        deadline = time.monotonic() + within_s
        while True:
            alive = [name for name, pid in self.nodes.items() if _running(pid)]
            if not alive or time.monotonic() >= deadline:
                return alive
            time.sleep(0.2)

    def left_behind(self) -> list[str]:
        return sorted(p.name for p in self.tmp_path.iterdir() if p.name not in ("run.mcap", "rpp_control_domains"))

    def recorded_states(self) -> int:
        return len(read_bag(self.bag, ["/joint_states"])["/joint_states"])


def _running(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.parametrize("signum, ignored_at_start, mode", [
    (signal.SIGTERM, False, "lockstep"), (signal.SIGINT, True, "lockstep"), (signal.SIGINT, False, "realtime")])
def test_a_signal_to_rpp_run_alone_stops_every_node_and_closes_the_bag(tmp_path, signum, ignored_at_start, mode):
    """SIGTERM from a supervisor, SIGINT to a run a script started in the background (the
    shell starts such jobs with SIGINT ignored), Ctrl-C to a real-time run: the nodes stop,
    the bag is complete, nothing is left, and the exit code is 128 + the signal."""
    with DomainLease() as domain:
        run = _Run(tmp_path, domain, mode, ignore_sigint=ignored_at_start)
        run.proc.send_signal(signum)
        code, err = run.finish()
        assert code == 128 + signum, err
        assert f"stopped by {signal.Signals(signum).name}" in err and err.count("Traceback") == 0
        assert run.survivors(within_s=0) == []
    assert run.recorded_states() > 100                                         # a complete, readable bag
    assert run.left_behind() == []                                              # no params file, no temp dir


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_sigkill_of_rpp_run_still_stops_every_node_and_the_recorder_closes_the_bag(tmp_path, mode):
    """``kill -9`` of ``rpp run`` cannot be handled by it: its nodes get SIGINT from the
    kernel when it dies (PR_SET_PDEATHSIG), so they stop as on Ctrl-C, the recorder closing
    the bag, and the params file was already gone once the nodes had read it."""
    with DomainLease() as domain:
        run = _Run(tmp_path, domain, mode)
        run.proc.kill()
        code, _ = run.finish()
        assert code == -signal.SIGKILL
        assert run.survivors() == []
    assert run.recorded_states() > 100
    assert run.left_behind() == []


@pytest.mark.parametrize("mode, node, signum", [
    *(("lockstep", node, signum) for node in MODULES for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL)),
    *(("realtime", node, signal.SIGTERM) for node in MODULES)])
def test_a_node_stopped_by_a_signal_fails_the_run_naming_it_and_stops_the_others(tmp_path, mode, node, signum):
    """A node of the run stopped from outside: ``rpp run`` ends with exit code 1 and one
    message naming the node and how it ended, stops the other nodes, and leaves a readable
    bag; when the recorder itself was killed, the message says how to recover the bag and
    ``rpp bag recover`` does."""
    with DomainLease() as domain:
        run = _Run(tmp_path, domain, mode)
        subprocess.run(["kill", f"-{signal.Signals(signum).name[3:]}", str(run.nodes[node])], check=True)
        code, err = run.finish()
        assert code == 1, err
        how = f"was killed by {signal.Signals(signum).name}" if signum == signal.SIGKILL else "stopped (exit code 0"
        assert f"run failed: node {node} {how}" in err, err
        assert err.count("Traceback") == 0, err
        assert run.survivors() == []
    assert run.left_behind() == []
    if node == "rpp_recorder" and signum == signal.SIGKILL:
        fixed = run.bag.with_name("run.recovered.mcap")
        assert f"rpp bag recover {run.bag} {fixed}" in err
        recovered = subprocess.run([str(RPP), "bag", "recover", str(run.bag), str(fixed)], capture_output=True,
                                   text=True, timeout=60)
        assert recovered.returncode == 0, recovered.stderr
        run.bag = fixed
    assert run.recorded_states() > 100


@pytest.mark.parametrize("module", ["rpp_sim.sim_node", "rpp_control.controller_node", "rpp_control.admittance_node"])
def test_a_signal_during_a_nodes_start_up_is_a_clean_stop(tmp_path, module):
    """SIGINT or SIGTERM while a node process is still importing or constructing (seconds on a
    loaded machine, when a run is stopped right after its start): exit code 0, no traceback."""
    with DomainLease() as domain:
        for delay, signum in ((0.2, signal.SIGINT), (1.0, signal.SIGTERM), (2.5, signal.SIGINT)):
            proc = subprocess.Popen([sys.executable, "-m", module], env=localhost_env(domain),
                                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            time.sleep(delay)
            proc.send_signal(signum)
            out, _ = proc.communicate(timeout=30)
            assert proc.returncode == 0 and "Traceback" not in out, (delay, out[-2000:])
