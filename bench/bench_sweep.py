"""How fast a sweep runs offline, next to one run over DDS (issue 12, "Sweeps").

One run on one machine prints:

(a) the baseline: one run of experiment 1 (``exp1_joint_pd_step``, its full duration) over
    DDS through :class:`rpp_control.harness.Harness`, the nodes as processes as ``rpp run``
    starts them: the wall time of the stepping (the harness's ``wall_time``) and of the
    whole run (start-up, recording and shut-down included);
(b) the same experiment swept offline (:func:`rpp_control.sweep.sweep`): ``--variants``
    variants (100 by default: K_p = s (400, 380, 250), s from 0.5 to 2), with ``jobs=1``
    (in this process) and ``jobs=N`` (the local process pool, N = the CPUs available;
    its start included): wall time, variants/s, steps/s, and the speed-up over (a);

and whether the goal, 100 variants in < 10 s, is met. The variant of (a) is checked against
its row of (b): the final q bit for bit. The machine may be shared: every figure is that of
one run, so indicative (other work only ever slows it). Never asserts.

Run: ``python bench/bench_sweep.py [--variants N] [--jobs N] [--plot FILE]``. The DDS run
uses ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a leased ROS domain (:mod:`rpp_msgs_py.dds`).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"   # before rclpy is imported anywhere
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

SCENARIO = "exp1_joint_pd_step"
KEY = "rpp_controller.joint_pd.kp"
BASE_KP = (400.0, 380.0, 250.0)
GOAL_VARIANTS, GOAL_SECONDS = 100, 10.0


def variants(n: int) -> list[dict[str, list[float]]]:
    """n variants of experiment 1: K_p = s (400, 380, 250), s evenly from 0.5 to 2."""
    return [{KEY: [float(s * k) for k in BASE_KP]} for s in np.linspace(0.5, 2.0, n)]


def dds_baseline(variant: dict[str, list[float]]) -> tuple[float, float, np.ndarray]:
    """(stepping wall time, whole-run wall time, final q) of one DDS run of ``variant``."""
    from rpp_control.harness import Harness
    from rpp_control.scenario import Scenario
    from rpp_control.sweep import apply_variant

    scenario = apply_variant(Scenario.load(SCENARIO), variant)
    started = time.perf_counter()
    with Harness() as harness:
        result = harness.run(scenario, processes=True)
        q_last = result.q[-1].copy()
    return result.wall_time, time.perf_counter() - started, q_last


def timed_sweep(runs: list[dict[str, list[float]]], jobs: int) -> tuple[float, float, list[dict]]:
    """(wall s, CPU s of this process, rows); with jobs=1 the CPU time is the sweep's own."""
    from rpp_control.sweep import sweep

    started, cpu = time.perf_counter(), time.process_time()
    rows = sweep(SCENARIO, runs, jobs=jobs)
    return time.perf_counter() - started, time.process_time() - cpu, rows


def main(argv: list[str] | None = None) -> int:
    from rpp_control.scenario import Scenario
    from rpp_control.sweep import available_jobs, plot

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--variants", type=int, default=GOAL_VARIANTS, help="variants of the sweep (default 100)")
    parser.add_argument("--jobs", type=int, default=None, help="workers of the parallel sweep (default: the CPUs)")
    parser.add_argument("--plot", default=None, metavar="FILE", help="also plot the sweep (.png, .svg or .pdf)")
    args = parser.parse_args(argv)
    if args.variants < 2:
        parser.error("--variants must be >= 2")
    jobs = args.jobs or available_jobs()
    scenario = Scenario.load(SCENARIO)
    steps = int(round(scenario.duration / float(scenario.parameters["rpp_sim"]["dt"])))
    runs = variants(args.variants)
    print(f"bench_sweep: {platform.node()}, {os.cpu_count()} CPUs ({available_jobs()} available; load average "
          f"{os.getloadavg()[0]:.2f} at start), Python {platform.python_version()}; {SCENARIO}, "
          f"{scenario.duration:g} s of sim time = {steps} steps a run")

    probe = len(runs) // 2
    dds_wall, dds_total, dds_q = dds_baseline(runs[probe])
    print(f"(a) 1 run over DDS (rpp_sim + rpp_controller + rpp_recorder processes): stepping {dds_wall:6.2f} s "
          f"({steps / dds_wall:6.0f} steps/s), whole run {dds_total:6.2f} s with start-up and shut-down")

    results = {}
    for n in dict.fromkeys((1, jobs)):
        wall, cpu, rows = timed_sweep(runs, n)
        results[n] = (wall, rows)
        done = sum(row["status"] == "done" for row in rows)
        print(f"(b) {len(rows)} variants offline, jobs={n}{' (in this process)' if n == 1 else ' (process pool)':19s}: "
              f"{wall:6.2f} s  {len(rows) / wall:6.1f} variants/s  {len(rows) * steps / wall:8.0f} steps/s  "
              f"{done} done; {len(rows) * dds_total / wall:5.0f} x the runs of (a) in the same time")
        if n == 1:
            cpu_variant = cpu / len(rows)
            print(f"    CPU time {cpu:.2f} s ({cpu_variant * 1e3:.0f} ms a variant, {steps / cpu_variant * 1e-3:.1f} k "
                  f"steps a CPU second): on {jobs} idle CPUs {GOAL_VARIANTS} variants would take about "
                  f"{GOAL_VARIANTS * cpu_variant / jobs:.1f} s (the wall times here include the machine's other work)")
    wall, rows = results[jobs]
    row_q = np.array([rows[probe][f"final_q.{joint}"] for joint in ("theta1", "d2", "d3")])
    same = ("identical (bit for bit)" if np.array_equal(row_q, dds_q)
            else f"DIFFERENT by {np.abs(row_q - dds_q).max():.1e}")
    print(f"    variant {probe} ({KEY} = {[round(k, 3) for k in runs[probe][KEY]]}): final q of the sweep and of (a) "
          f"{same}")
    per_variant = wall / len(rows)
    estimate = GOAL_VARIANTS * per_variant
    verdict = "meets" if estimate < GOAL_SECONDS else "BELOW"
    print(f"goal: {GOAL_VARIANTS} variants in < {GOAL_SECONDS:g} s with jobs={jobs}: "
          f"{estimate:.2f} s{' (scaled from ' + str(len(rows)) + ')' if len(rows) != GOAL_VARIANTS else ''} "
          f"-> {verdict} the goal; speed-up jobs={jobs} over jobs=1: {results[1][0] / wall:.2f}")
    if args.plot:
        print(f"plot {plot(rows, KEY + '[0]', ['final_error', 'max_torque'], args.plot)}")
    print(f"load average now {os.getloadavg()[0]:.2f}: other work on the machine lowers every rate")
    return 0


if __name__ == "__main__":      # the process pool's workers import this module: keep the run here
    raise SystemExit(main())
