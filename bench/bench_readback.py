"""How long reading a run back takes, and how much memory, old path against new (issue 12).

For real lockstep runs of ``exp1_joint_pd_step`` recorded by ``rpp run`` (the nodes as
processes, as a user runs them) at 10 s and 120 s of sim time, and for one hour, it
prints the wall time and the peak memory of a child process doing only the read:

- ``old``: the path before issue 12 (kept here, :func:`old_load_signals`): read_bag
  deserializes every message of every topic into rclpy objects, then arrays are built;
- ``new``: :func:`rpp_control.results.load_signals`, every signal;
- ``joint_states``: ``load_signals(bag, ["joint_states"])`` (what ``result.q`` reads);
- ``summary``: :meth:`RunResult.summary` on a result whose signals are read lazily (what
  ``rpp run`` prints at the end of a run);
- ``plot``: :func:`rpp_control.plots.load_run`, what ``rpp plot`` and ``rpp figures`` read
  (every signal, the run's parameters and the first message of the law's topics).

Memory is the child's peak resident set (``ru_maxrss``), in total and above what the
imports alone took; the arrays' own size is shown next to it. Time is the best of
``--repeat`` reads (the machine may be shared: the figures are noisy, never asserted).
While the runs are recorded, the resident set of every process of the run (simulator,
controller, recorder) is sampled, to show it stays flat, and ``rpp run``'s own peak (its
``ru_maxrss`` at exit: the run and its summary, what the user waits on) is held against the goal.

The hour: by default a bag of 3.6 M /joint_states (one hour at 1 kHz) is synthesized
with the recorder's writer (:class:`rpp_msgs_py.bag.BagWriter`) and read back (the old
path only with ``--old-hour``: it needs several GB and minutes); ``--hours 1`` records a
real one-hour run instead (about 25-30 min of wall time here).

Run: ``python bench/bench_readback.py [--durations 10 120] [--hours 1] [--workdir DIR]``.
Every process runs with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``; ``rpp run`` leases a
ROS domain of its own (:mod:`rpp_msgs_py.dds`).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"   # before rclpy is imported anywhere
ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

SCENARIO = "exp1_joint_pd_step"
GOAL_TIME_S, GOAL_MB = 2.0, 150.0
PEAK_PREFIX = "rpp run peak resident set kB: "
T0_NS = 1_700_000_000_000_000_000
MODES = ("old", "new", "joint_states", "summary", "plot")


# --- the old path, the baseline ------------------------------------------------------------------

def old_load_signals(bag: Path) -> dict[str, dict[str, Any]]:
    """load_signals before issue 12: every message of every topic deserialized with rclpy
    (:func:`rpp_msgs_py.bag_reader.read_bag`), then the arrays built from the objects. The copy the
    tests check the new path against (``test/test_readback.py``), so both compare with one baseline."""
    sys.path.insert(0, str(ROOT / "test"))
    from test_readback import _old_load_signals

    return _old_load_signals(bag)


# --- the child: one read, measured ---------------------------------------------------------------

def _maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def child(mode: str, bag: Path) -> dict[str, Any]:
    """Read ``bag`` the ``mode`` way in this process; time, peak RSS, RSS after the imports,
    and the size of the arrays obtained."""
    import numpy as np  # noqa: F401

    from rpp_control.results import RunResult, RunSignals, load_signals
    from rpp_control.plots import load_run
    from rpp_control.scenario import Scenario
    from rpp_msgs_py.bag_reader import RawBagReader, read_bag  # noqa: F401

    scenario = Scenario.load(SCENARIO)
    with RawBagReader(bag) as reader:
        steps = max(reader.message_counts().get("/joint_states", 1) - 1, 0)
    imports_mb = _maxrss_mb()
    started = time.perf_counter()
    if mode == "old":
        signals = old_load_signals(bag)
    elif mode == "new":
        signals = load_signals(bag)
    elif mode == "joint_states":
        signals = load_signals(bag, ["joint_states"])
    elif mode == "plot":
        signals = dict(load_run(bag, scenario).signals)
    elif mode == "summary":
        result = RunResult(scenario, bag, {"status": "done", "steps": steps}, 1.0)
        result.summary()
        assert isinstance(result.signals, RunSignals)
        signals = {key: result.signals[key] for key in result.signals.loaded}
    else:
        raise ValueError(mode)
    elapsed = time.perf_counter() - started
    array_bytes = sum(a.nbytes for s in signals.values() for a in s.values())
    rows = len(signals["joint_states"]["t"]) if "joint_states" in signals else 0
    return {"mode": mode, "time_s": elapsed, "peak_mb": _maxrss_mb(), "imports_mb": imports_mb,
            "arrays_mb": array_bytes / 2**20, "rows": rows, "keys": sorted(signals)}


def measure(mode: str, bag: Path, repeat: int) -> dict[str, Any]:
    """The best time of ``repeat`` child processes reading ``bag`` (each from the page
    cache after the first), with that child's memory figures."""
    best: dict[str, Any] | None = None
    for _ in range(repeat):
        out = subprocess.run([sys.executable, __file__, "--child", mode, str(bag)], capture_output=True, text=True,
                             env=dict(os.environ, PYTHONPATH=str(ROOT)))
        if out.returncode != 0:
            raise RuntimeError(f"reading {bag} ({mode}) failed:\n{out.stderr[-3000:]}")
        figures = json.loads(out.stdout.strip().splitlines()[-1])
        if best is None or figures["time_s"] < best["time_s"]:
            best = figures
    assert best is not None
    return best


# --- the bags ------------------------------------------------------------------------------------

class RssSampler:
    """Samples the resident set of every descendant process of ``pid`` twice a second
    (from /proc), by the module it runs (``-m rpp_sim.sim_node`` -> rpp_sim.sim_node)."""

    def __init__(self, pid: int, period: float = 0.5) -> None:
        self.pid, self.period = pid, period
        self.samples: dict[str, list[tuple[float, float]]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    @staticmethod
    def _processes() -> dict[int, tuple[int, str, float]]:
        """pid -> (parent pid, name, RSS MB) of every process readable."""
        out = {}
        for entry in os.listdir("/proc"):
            if not entry.isdigit():
                continue
            try:
                status = Path(f"/proc/{entry}/status").read_text()
                argv = Path(f"/proc/{entry}/cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
            rss = float(fields.get("VmRSS", "0 kB").split()[0]) / 1024.0
            args = [a.decode(errors="replace") for a in argv if a]
            name = args[args.index("-m") + 1] if "-m" in args[:-1] else " ".join(args[:2])
            out[int(entry)] = (int(fields.get("PPid", "0")), name, rss)
        return out

    def _run(self) -> None:
        started = time.monotonic()
        while not self._stop.is_set():
            procs = self._processes()
            for pid, (_, name, rss) in procs.items():
                ancestor, depth = pid, 0
                while ancestor not in (0, 1, self.pid) and depth < 10:
                    ancestor, depth = procs.get(ancestor, (0, "", 0.0))[0], depth + 1
                if ancestor == self.pid or pid == self.pid:
                    label = "rpp run (harness)" if pid == self.pid else name
                    self.samples.setdefault(label, []).append((time.monotonic() - started, rss))
            self._stop.wait(self.period)

    def stop(self) -> dict[str, dict[str, float]]:
        """Per process: RSS at a quarter of its life, near its end, and the peak (MB)."""
        self._stop.set()
        self._thread.join()
        out = {}
        for name, samples in self.samples.items():
            if len(samples) < 4:
                continue
            rss = [r for _, r in samples]
            out[name] = {"at_25%": rss[len(rss) // 4], "at_95%": rss[int(len(rss) * 0.95)], "peak": max(rss),
                         "samples": len(rss)}
        return out


def record(duration: float, bag: Path) -> dict[str, dict[str, float]]:
    """A lockstep run of SCENARIO by ``rpp run`` (nodes as processes), its RSS samples."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("ROS_DOMAIN_ID", None)                     # rpp run leases a domain of its own
    bag.unlink(missing_ok=True)
    started = time.monotonic()
    # rpp run as its console script runs it, then its own peak resident set (the run and its summary)
    run_then_peak = ("import resource, sys; from rpp_control.cli import main; code = main(sys.argv[1:]); "
                     f"print({PEAK_PREFIX!r} + str(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss), "
                     "file=sys.stderr); sys.exit(code)")
    proc = subprocess.Popen([sys.executable, "-c", run_then_peak, "run", SCENARIO, "--duration", str(duration),
                             "--bag", str(bag), "--json"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    sampler = RssSampler(proc.pid)
    out, err = proc.communicate()
    memory = sampler.stop()
    if proc.returncode != 0:
        raise RuntimeError(f"rpp run failed ({proc.returncode}):\n{err[-3000:]}")
    peak_kb = [line[len(PEAK_PREFIX):] for line in err.splitlines() if line.startswith(PEAK_PREFIX)]
    if peak_kb and "rpp run (harness)" in memory:
        memory["rpp run (harness)"]["peak"] = int(peak_kb[-1]) / 1024.0     # exact, where the samples may miss it
    summary = json.loads(out[out.index("{"):])          # after the "running ..." line
    print(f"  recorded {bag.name}: {summary['steps']} steps in {time.monotonic() - started:.1f} s wall "
          f"(real-time factor {summary['real_time_factor']:.2f}), {bag.stat().st_size / 2**20:.1f} MiB", flush=True)
    return memory


def synthesize_hour(bag: Path, steps: int = 3_600_000) -> None:
    """``steps`` + 1 /joint_states of the RPP arm at 1 kHz (one hour), written as the
    recorder writes them (BagWriter, its default chunking), values of a damped step."""
    import numpy as np

    from rpp_msgs_py.bag import BagWriter
    from rpp_msgs_py.cdr import JointStateCodec

    codec = JointStateCodec(("theta1", "d2", "d3"))
    target = np.array([0.3, -0.1, 0.1])
    started = time.monotonic()
    tmp = bag.with_suffix(".partial.mcap")
    with BagWriter(tmp) as writer:
        writer.add_topic("/joint_states", "sensor_msgs/msg/JointState")
        for k in range(steps + 1):
            t = k * 1e-3
            decay = np.exp(-5.0 * (t % 10.0))
            q = target * (1.0 - decay)
            writer.write("/joint_states", codec.encode(k * 1_000_000, q, 5.0 * target * decay, 100.0 * q),
                         log_time_ns=T0_NS + k * 500_000)              # recorded at twice real time
    tmp.rename(bag)
    print(f"  synthesized {bag.name}: {steps + 1} /joint_states in {time.monotonic() - started:.1f} s, "
          f"{bag.stat().st_size / 2**20:.0f} MiB", flush=True)


# --- the report ----------------------------------------------------------------------------------

def _row(label: str, messages: int, figures: dict[str, Any]) -> str:
    return (f"{label:14s} {messages:>10d}  {figures['mode']:13s} {figures['time_s']:8.3f} "
            f"{figures['peak_mb']:9.1f} {figures['peak_mb'] - figures['imports_mb']:9.1f} "
            f"{figures['arrays_mb']:8.1f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--durations", type=float, nargs="*", default=[10.0, 120.0],
                        help="sim seconds of the recorded runs (default: 10 120)")
    parser.add_argument("--hours", type=float, default=0.0,
                        help="also record a real run this long (e.g. 1); default: synthesize a 1 h bag instead")
    parser.add_argument("--no-hour", action="store_true", help="neither record nor synthesize the hour")
    parser.add_argument("--old-hour", action="store_true", help="read the hour the old way too (GBs, minutes)")
    parser.add_argument("--repeat", type=int, default=3, help="reads per figure; the best time is shown")
    parser.add_argument("--workdir", default=None, help="where the bags go (kept; reused if present)")
    parser.add_argument("--child", nargs=2, metavar=("MODE", "BAG"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.child[0], Path(args.child[1]))))
        return 0

    from rpp_msgs_py.bag_reader import RawBagReader

    workdir = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="bench_readback_"))
    workdir.mkdir(parents=True, exist_ok=True)
    print(f"bags in {workdir}; {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}", flush=True)
    bags: list[tuple[str, Path, tuple[str, ...]]] = []
    memory: dict[str, dict[str, dict[str, float]]] = {}
    for duration in args.durations:
        bag = workdir / f"{SCENARIO}_{duration:g}s.mcap"
        if not bag.exists():
            memory[f"{duration:g} s"] = record(duration, bag)
        bags.append((f"{duration:g} s", bag, MODES))
    if args.hours > 0:
        bag = workdir / f"{SCENARIO}_{args.hours:g}h.mcap"
        if not bag.exists():
            memory[f"{args.hours:g} h"] = record(args.hours * 3600.0, bag)
        bags.append((f"{args.hours:g} h", bag, MODES if args.old_hour else MODES[1:]))
    elif not args.no_hour:
        bag = workdir / "synthetic_1h_joint_states.mcap"
        if not bag.exists():
            synthesize_hour(bag)
        bags.append(("1 h synthetic", bag, ("old", "new") if args.old_hour else ("new",)))

    print(f"\n{'bag':14s} {'messages':>10s}  {'read':13s} {'time s':>8s} {'peak MB':>9s} {'+ MB':>9s} "
          f"{'arrays MB':>8s}")
    results: dict[str, dict[str, dict[str, Any]]] = {}
    for label, bag, modes in bags:
        with RawBagReader(bag) as reader:
            messages = sum(reader.message_counts().values())
        for mode in modes:
            figures = measure(mode, bag, 1 if mode == "old" and "h" in label else args.repeat)
            results.setdefault(label, {})[mode] = figures
            print(_row(label, messages, figures), flush=True)
    print("\npeak MB: the reading process's peak resident set; + MB: above its imports (rclpy, numpy, mcap); "
          "arrays MB: the signals returned")

    for label, per_process in memory.items():
        print(f"\nresident set of the processes of the {label} run (MB, sampled twice a second):")
        for name, figures in sorted(per_process.items()):
            print(f"  {name:32s} at 25 % {figures['at_25%']:7.1f}   at 95 % {figures['at_95%']:7.1f}   "
                  f"peak {figures['peak']:7.1f}   ({figures['samples']} samples)")

    goal = results.get("120 s")
    if goal:
        print("\n120 s run against the goal (<= 2 s, <= 150 MB):")
        for mode in ("old", "new", "summary", "plot"):
            if mode in goal:
                f = goal[mode]
                verdict = "meets" if f["time_s"] <= GOAL_TIME_S and f["peak_mb"] <= GOAL_MB else "misses"
                print(f"  {mode:8s} {f['time_s']:7.3f} s, peak {f['peak_mb']:6.1f} MB "
                      f"({f['peak_mb'] - f['imports_mb']:.1f} MB above the imports): {verdict} the goal")
        harness = memory.get("120 s", {}).get("rpp run (harness)")
        if harness:      # the run and its summary, in the process a user waits on
            verdict = "meets" if harness["peak"] <= GOAL_MB else "misses"
            print(f"  rpp run  peak {harness['peak']:6.1f} MB over the whole run and its summary (its own ru_maxrss): "
                  f"{verdict} the goal's memory")
        if "old" in goal and "new" in goal:
            new, old = goal["new"], goal["old"]
            above = (new["peak_mb"] - new["imports_mb"]) / max(old["peak_mb"] - old["imports_mb"], 1e-9)
            print(f"  new / old: {new['time_s'] / old['time_s']:.3f} of the time, {above:.3f} of the memory "
                  "above the imports")
    return 0


if __name__ == "__main__":
    sys.exit(main())
