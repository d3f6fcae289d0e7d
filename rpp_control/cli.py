"""``rpp``: the command line of the stack.

- ``rpp run [SCENARIO] [--duration S] [--bag PATH] [--set node.param=value ...] [--domain-id N]``:
  run a scenario with the nodes over DDS (each its own process unless ``--in-process``),
  write the bag, print a summary. The scenario, the overrides, the duration and the bag
  path are checked against the nodes' parameter specs before anything starts (one
  ``rpp: error:`` line, exit code 2). The run uses ROS domain ``--domain-id``, else
  ``ROS_DOMAIN_ID`` when set (so that ``ros2 topic echo`` in another terminal with the same
  domain and ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` sees it), else one leased for it.
- ``rpp model --q Q1 Q2 Q3 [--qdot ...]``: the report's HW1-HW5 at a state: H_e^b, H_e^0,
  Jacobians, B, C, g, energies, the operational-space model; ``--base-parameters`` adds the
  identifiable parameter combinations of the Slotine-Li regressor (report 5.10).
- ``rpp scenarios``: list the built-in scenarios.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sys
import textwrap
from pathlib import Path
from typing import TYPE_CHECKING, Iterator

import numpy as np

if TYPE_CHECKING:
    from rpp_sim.model import ArmModel

    from .results import RunResult
    from .scenario import Scenario


def _table(title: str, m: np.ndarray, rows: list[str] | None = None, cols: list[str] | None = None) -> str:
    m = np.atleast_2d(np.asarray(m, dtype=float))
    m = np.where(np.abs(m) < 1e-13, 0.0, m)
    rows = rows or [""] * m.shape[0]
    cols = cols or [""] * m.shape[1]
    width = max(12, *(len(c) + 2 for c in cols))
    label = max(len(r) for r in rows)
    lines = [title]
    if any(cols):
        lines.append(" " * (label + 2) + "".join(c.rjust(width) for c in cols))
    for name, row in zip(rows, m):
        lines.append("  " + name.ljust(label) + "".join(f"{v:{width}.6g}" for v in row))
    return "\n".join(lines)


def cmd_model(args: argparse.Namespace) -> int:
    from rpp_sim.description import JOINT_NAMES, RppParameters
    from rpp_sim.model import RppModel

    params = RppParameters.from_yaml(args.robot) if args.robot else RppParameters()
    model = RppModel(params)
    q, qdot = np.array(args.q, dtype=float), np.array(args.qdot, dtype=float)
    model.check_state(q, qdot)
    outside = [f"{name} = {v:g} not in [{lo:g}, {hi:g}]" for name, v, lo, hi
               in zip(JOINT_NAMES, q, model.q_min, model.q_max) if not lo - 1e-12 <= v <= hi + 1e-12]
    if outside:
        print(f"rpp: warning: q is outside the joint limits ({'; '.join(outside)}): the model is evaluated "
              "there anyway, but the arm cannot reach it", file=sys.stderr)
    j, xyz = list(JOINT_NAMES), ["x", "y", "z"]
    hom = ["x", "y", "z", "1"]
    b_a, c_a_xdot, g_a = model.operational_space(q, qdot)
    out = [
        f"RPP arm at q = {q.tolist()}, qdot = {qdot.tolist()}",
        "HW1  kinematics",
        _table("H_e^b (end effector in base frame b)", model.fk(q, "b"), hom, ["x_e", "y_e", "z_e", "p"]),
        _table("H_e^0 (end effector in DH frame 0)", model.fk(q, "0"), hom, ["x_e", "y_e", "z_e", "p"]),
        _table("geometric Jacobian J in frame 0 [J_P; J_O]", model.geometric_jacobian(q, "0"),
               ["vx", "vy", "vz", "wx", "wy", "wz"], j),
        _table("geometric Jacobian J in frame b [J_P; J_O]", model.geometric_jacobian(q, "b"),
               ["vx", "vy", "vz", "wx", "wy", "wz"], j),
        _table("analytical Jacobian J_A (position task, frame 0)", model.analytical_jacobian(q), xyz, j),
        _table("Jdot_A", model.analytical_jacobian_dot(q, qdot), xyz, j),
        f"  det J_A = {np.linalg.det(model.analytical_jacobian(q)):.6g} (= l1 + l3 + d3)",
        "HW2  energies",
        f"  kinetic T = {model.kinetic_energy(q, qdot):.6g} J",
        f"  potential U = {model.potential_energy(q):.6g} J (heights from frame b; "
        f"from frame 0: {model.potential_energy(q) - params.g * params.l0 * (params.m1 + params.m2 + params.m3):.6g} J)",
        "HW3/HW4  dynamics (B qdd + C qd + g = tau; RNE agrees)",
        _table("B(q)", model.inertia(q), j, j),
        _table("C(q, qdot)", model.coriolis(q, qdot), j, j),
        _table("g(q)", model.gravity(q)[None, :], ["g"], j),
        _table("C qdot + g (= RNEA with qdd = 0)", model.inverse_dynamics(q, qdot, np.zeros(3))[None, :], ["n"], j),
        "HW5  operational space (frame 0)",
        _table("B_A", b_a, xyz, xyz),
        _table("C_A xdot", c_a_xdot[None, :], ["C_A xdot"], xyz),
        _table("g_A", g_a[None, :], ["g_A"], xyz),
    ]
    if args.base_parameters:
        out.append(_base_parameters_text(model))
    print("\n".join(out))
    return 0


def _base_parameters_text(model: "ArmModel") -> str:
    """The identifiable combinations of the Slotine-Li regressor's parameters (report 5.10)."""
    base = model.base_parameters(friction=True)
    p, r = len(base.names), base.rank
    absent = len(base.unidentifiable)
    regrouped = p - r - absent
    no_friction = model.base_parameters(friction=False).rank
    lines = [
        "Base parameters (report 5.10: Y(q, qd, qd_r, qdd_r) pi = B qdd_r + C qd_r + g + F_v qd_r)",
        f"  {r} of the {p} dynamic parameters are identifiable; the other {p - r} never act on the torques on their own:",
        f"  {regrouped} enter only through the combinations below, {absent} not at all (zero regressor column).",
        f"  Values of this model (beta = pi_indep + K pi_dep); without friction: {no_friction} of {p - model.nq}.",
    ]
    width = max(len(c) for c in base.combinations())
    for k, (combo, value) in enumerate(zip(base.combinations(), base.values), start=1):
        value = 0.0 if abs(value) < 1e-15 else value
        lines.append(f"  beta{k:<3d} {combo.ljust(width)} = {value:.6g}")
    lines += textwrap.wrap("not identifiable at all: " + ", ".join(base.unidentifiable), width=100,
                           initial_indent="  ", subsequent_indent="    ")
    return "\n".join(lines)


def _domain_id(args: argparse.Namespace) -> int | None:
    """The ROS domain the user asked for: --domain-id, else ROS_DOMAIN_ID; None: lease one."""
    from rpp_msgs_py.dds import domain_id_from

    if args.domain_id is not None:
        return domain_id_from(args.domain_id, "--domain-id")
    env = os.environ.get("ROS_DOMAIN_ID", "").strip()
    return domain_id_from(env, "ROS_DOMAIN_ID") if env else None


class _Stopped(Exception):
    """SIGINT or SIGTERM reached ``rpp run``: unwind, stopping the nodes and closing the bag."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum, self.name = signum, signal.Signals(signum).name


@contextlib.contextmanager
def _stop_on_signals() -> Iterator[None]:
    """SIGINT and SIGTERM stop the run in order (the harness stops every node, the recorder
    closes the bag, temporary files go), then ``rpp run`` exits with 128 + the signal: also
    when SIGINT came in ignored (a background job of a script) or SIGTERM from a supervisor.
    A second signal during the unwinding gets its previous handling."""
    def stop(signum: int, frame: object) -> None:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        raise _Stopped(signum)

    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


#: Runs longer than this (s of sim time) show their progress on a terminal.
PROGRESS_MIN_S = 3.0


class _Progress:
    """One line on a terminal, rewritten as the simulator reports: sim time and real-time factor."""

    def __init__(self, duration: float) -> None:
        self.duration, self.shown = duration, False

    def __call__(self, status: dict) -> None:
        if status.get("status") not in ("running", "paused"):
            return
        t, rtf = float(status.get("t", 0.0)), status.get("real_time_factor")
        rate = f", real-time factor {float(rtf):.2f}" if rtf is not None else ""
        print(f"\r  t = {t:7.3f} s of {self.duration:g} s ({100 * t / self.duration:3.0f} %){rate}   ",
              end="", flush=True)
        self.shown = True

    def close(self) -> None:
        if self.shown:
            print("\r" + " " * 72 + "\r", end="", flush=True)


def _scenario_of_bag(path: Path) -> "Scenario":
    """The scenario a bag records (its ``rpp.scenario`` metadata), to run it again."""
    from rpp_msgs_py.bag import BagError
    from rpp_msgs_py.bag_reader import read_run_metadata

    from .scenario import Scenario

    try:
        recorded = read_run_metadata(path)["scenario"]
    except (BagError, OSError) as exc:
        raise ValueError(f"--from-bag {path}: {exc}") from exc
    if recorded is None:
        raise ValueError(f"--from-bag {path}: the bag records no scenario (it was not written by rpp run or the "
                         "harness)")
    return Scenario.from_mapping(dict(recorded), source=f"the scenario recorded in {path}")


def cmd_run(args: argparse.Namespace) -> int:
    from .harness import Harness, check_run
    from .results import RunError
    from .scenario import Scenario

    if args.from_bag and args.scenario:
        raise ValueError("give a scenario or --from-bag, not both")
    base = _scenario_of_bag(Path(args.from_bag)) if args.from_bag else Scenario.load(args.scenario)
    scenario = base.with_overrides(args.set or [])
    bag = Path(args.bag) if args.bag else Path("runs") / f"{scenario.name}.mcap"
    if args.from_bag and bag.resolve() == Path(args.from_bag).resolve():
        raise ValueError(f"--from-bag {args.from_bag}: the new run would write over it; give --bag")
    # Everything is checked before anything is written or started.
    scenario, duration = check_run(scenario, args.duration, bag)
    domain_id = _domain_id(args)
    try:
        with Harness(domain_id=domain_id) as harness, _stop_on_signals():
            how = ("leased for this run; set ROS_DOMAIN_ID or --domain-id to choose" if harness.domain_leased else
                   "yours" if harness.domain_exclusive else "yours, held by another rpp process too")
            print(f"running '{scenario.name}': {scenario.description} ({duration:g} s sim time) on ROS domain "
                  f"{harness.domain_id} ({how})", flush=True)
            progress = _Progress(duration) if sys.stdout.isatty() and duration > PROGRESS_MIN_S else None
            try:
                result = harness.run(scenario, duration=duration, bag=bag, processes=not args.in_process,
                                     on_status=progress, timeout=args.timeout)
            finally:
                if progress is not None:
                    progress.close()
    except RunError as exc:
        print(f"run failed: {exc}", file=sys.stderr)
        return 1
    except _Stopped as stop:        # the nodes are stopped and the bag closed by the with blocks above
        print(f"rpp: stopped by {stop.name}: the nodes are stopped, the bag {bag} is closed", file=sys.stderr)
        return 128 + stop.signum
    s = result.summary()
    rest = _rest_against_prediction(result)
    if rest:
        s["rest"] = rest
    realtime = _realtime_summary(result.status)
    if realtime:
        s["realtime"] = realtime
    print(json.dumps(s, indent=2) if args.json else summary_text(s))
    return 0 if s["status"] == "done" else 1


def summary_text(s: dict) -> str:
    """What ``rpp run`` prints at the end (without ``--json``): the figures of the summary
    ``s``, its rest against the prediction and real-time figures when it has them, and a line
    per warning (a node that died while the run went on, messages the recorder lost)."""
    fmt = lambda v: "[" + ", ".join(f"{x:.3g}" for x in v) + "]"  # noqa: E731
    lines = [f"status            {s['status']}",
             f"steps             {s['steps']} ({s['sim_time_s']:.3f} s sim time in {s['wall_time_s']:.2f} s wall, "
             f"real-time factor {s['real_time_factor']:.2f})",
             f"final |error|     {fmt(s['final_error'])}",
             f"max |error|       {fmt(s['max_error'])}",
             f"max |torque|      {fmt(s['max_torque'])}",
             f"dropped commands  {s['dropped_commands']}",
             f"bag               {s['bag']}"]
    rest, realtime = s.get("rest"), s.get("realtime")
    if rest:
        lines.append(f"rest along {rest['axis']}       measured {rest['position']:.6f} m, {rest['force']:.5g} N; "
                     f"predicted {rest['predicted_position']:.6f} m, {rest['predicted_force']:.5g} N ({rest['law']})")
    if realtime:
        lines += [f"real time         {100 * realtime['fresh_fraction']:.2f} % fresh command steps "
                  f"({realtime['fresh_command_steps']} of "
                  f"{realtime['fresh_command_steps'] + realtime['stale_command_steps']}), {realtime['late_steps']} "
                  f"late steps, {realtime['missed_deadlines']} missed deadlines",
                  f"step period       median {1e3 * realtime['step_period_median']:.3f} ms, p99 "
                  f"{1e3 * realtime['step_period_p99']:.3f} ms, max {1e3 * realtime['step_period_max']:.3f} ms"]
    lines += [f"warning           {warning}" for warning in s.get("warnings", [])]
    return "\n".join(lines)


#: What the simulator's status says of a real-time run (absent in lockstep).
REALTIME_KEYS = ("fresh_command_steps", "stale_command_steps", "fresh_fraction", "late_steps", "missed_deadlines",
                 "step_period_median", "step_period_p99", "step_period_max")


def _realtime_summary(status: dict) -> dict | None:
    """A real-time run's fresh and stale command steps, late steps, missed deadlines and step
    period figures (s) from the simulator's final status; None in lockstep."""
    if "fresh_command_steps" not in status:
        return None
    return {key: status.get(key, 0) for key in REALTIME_KEYS}


def _rest_against_prediction(result: "RunResult") -> dict | None:
    """For an interaction run: the rest along the wall normal and the contact force, with
    the analytic prediction (:mod:`rpp_control.rest_points`)."""
    from rpp_sim.model import RppModel

    from .rest_points import AXES, predict_run

    predicted = predict_run(result.scenario, result.steps * float(result.scenario.parameters["rpp_sim"].get("dt", 1e-3)))
    if predicted is None or len(result.q) == 0:
        return None
    i = AXES[predicted.axis]
    force = result.signals["contact_wrench"]["force"]
    return {"law": predicted.law, "axis": predicted.axis,
            "position": float(RppModel().ee_position(result.q[-1])[i]), "force": float(force[-1, i]) if len(force) else 0.0,
            "predicted_position": float(predicted.position), "predicted_force": float(predicted.force)}


def cmd_scenarios(args: argparse.Namespace) -> int:
    from .scenario import Scenario, available_scenarios

    for name in available_scenarios():
        sc = Scenario.load(name)
        print(f"{name:40s} {sc.duration:5.1f} s  {sc.description}")
    return 0


SWEEP_HELP = """\
Run many variants of a scenario offline (no DDS: the nodes' laws and simulator step in a plain
loop, bit for bit a lockstep run), one process per CPU, and print one line of figures per variant.

--set-grid NODE.PARAM=ALTERNATIVES: ALTERNATIVES is a YAML list whose every element is one value
of the parameter; the variants are every combination of all --set-grid lists. A list-valued
parameter's alternatives are lists, so they take their own brackets:
  --set-grid 'rpp_controller.joint_pd.kp=[[100,100,100],[400,380,250]]'   (2 variants)
  --set-grid 'rpp_sim.wall.stiffness=[5,50,500]'                          (3 variants)
The outer brackets may be left out ('...kp=[100,100,100],[400,380,250]', 'stiffness=5,50,500');
an alternative given twice is refused ('kp=[10,10,10]' is three times 10: write kp=[[10,10,10]]).
"""


def add_sweep_command(sub: "argparse._SubParsersAction") -> None:
    """The ``rpp sweep`` subcommand (issue 12, "Sweeps"; :mod:`rpp_control.sweep`)."""
    sweep = sub.add_parser("sweep", help="run many variants of a scenario offline, in parallel: a table, CSV and plot",
                           description=SWEEP_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    sweep.add_argument("scenario", help="scenario name or YAML path")
    sweep.add_argument("--set-grid", action="append", default=[], metavar="NODE.PARAM=[A,B,...]",
                       help="alternatives of a parameter, a YAML list (repeatable: the variants are the product)")
    sweep.add_argument("--set", action="append", default=[], metavar="NODE.PARAM=VALUE",
                       help="override a parameter for every variant (repeatable)")
    sweep.add_argument("--duration", type=float, default=None, help="sim time of each run, s (default: the scenario's)")
    sweep.add_argument("--jobs", type=int, default=None, metavar="N",
                       help="worker processes (default: the CPUs available; 1: in this process)")
    sweep.add_argument("--csv", default=None, metavar="FILE", help="write the rows to this CSV file")
    sweep.add_argument("--plot", default=None, metavar="FILE", help="plot the figures against --x (.png, .svg or .pdf)")
    sweep.add_argument("--x", default=None, metavar="KEY",
                       help="the plot's x: a swept parameter, KEY[i] for element i of a list (default: the first "
                       "--set-grid parameter)")
    sweep.add_argument("--y", action="append", default=None, metavar="KEY",
                       help="a figure to plot: final_error, max_error, max_torque, final_q (every axis) or a column "
                       "such as max_error.d2 (repeatable; default: final_error and max_torque)")
    sweep.set_defaults(func=cmd_sweep)


def cmd_sweep(args: argparse.Namespace) -> int:
    """``rpp sweep``: the variants' table and the wall time; the CSV and the plot if asked.
    Everything is checked before anything runs (one ``rpp: error:`` line)."""
    import time

    from .offline import build_offline
    from .scenario import Scenario
    from .sweep import (available_jobs, check_plot_keys, check_variants, grid, parse_grid_assignment, plot, sweep,
                        write_csv)

    alternatives: dict[str, list] = {}
    for item in args.set_grid:
        key, values = parse_grid_assignment(item)
        if key in alternatives:
            raise ValueError(f"--set-grid '{item}': {key} is given twice; put all its alternatives in one list")
        alternatives[key] = values
    if args.jobs is not None and args.jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {args.jobs}")
    x_key = args.x or next(iter(alternatives), None)
    y_keys = args.y or ["final_error", "max_torque"]
    for option, path in (("--csv", args.csv), ("--plot", args.plot)):
        if path and Path(path).is_dir():
            raise ValueError(f"{option} {path} is a directory: give a file name")
    if args.plot:
        if Path(args.plot).suffix.lower() not in (".png", ".svg", ".pdf"):
            raise ValueError(f"--plot {args.plot}: the file must end in .png, .svg or .pdf")
        if x_key is None:
            raise ValueError("--plot needs --x or a --set-grid parameter to plot against")
        check_plot_keys(x_key, y_keys, list(alternatives))
    scenario = Scenario.load(args.scenario).with_overrides(args.set)
    variants = grid(alternatives) if alternatives else [{}]
    check_variants(scenario, variants)       # as sweep() does, but before the first line is printed
    build_offline(scenario, args.duration)
    jobs = min(args.jobs or available_jobs(), len(variants))
    print(f"sweeping '{scenario.name}': {len(variants)} variant{'s' if len(variants) != 1 else ''} offline, "
          f"{jobs} process{'es' if jobs != 1 else ''}", flush=True)
    started = time.perf_counter()
    rows = sweep(scenario, variants, jobs=jobs, duration=args.duration)
    wall = time.perf_counter() - started
    fmt = lambda values: "[" + ", ".join(f"{v:.3g}" for v in values) + "]"  # noqa: E731
    keys = list(alternatives)
    table = [["#", *keys, "status", "steps", "final |error|", "max |error|", "max |torque|"]]
    for row in rows:
        shown = [row.get(k) if isinstance(row.get(k), str) else json.dumps(row.get(k)) for k in keys]
        cells = [str(row["variant"]), *shown, row["status"], str(row["steps"])]
        if row["status"] == "done":
            cells += [fmt(v for k, v in row.items() if k.startswith(f"{figure}."))
                      for figure in ("final_error", "max_error", "max_torque")]
        else:
            cells.append(row["reason"])
        table.append(cells)
    widths: dict[int, int] = {}
    for cells in table:                 # the last cell of a line (figures, or a failed run's reason) is not padded
        for i, cell in enumerate(cells[:-1]):
            widths[i] = max(widths.get(i, 0), len(cell))
    for cells in table:
        print("  " + "  ".join(cell.ljust(widths[i]) if i < len(cells) - 1 else cell for i, cell in enumerate(cells)))
    failed = sum(row["status"] != "done" for row in rows)
    print(f"{len(rows)} variants ({failed} failed) in {wall:.2f} s wall: {len(rows) / wall:.1f} variants/s on "
          f"{jobs} process{'es' if jobs != 1 else ''}")
    if args.csv:
        print(f"csv   {write_csv(rows, args.csv)}")
    if args.plot and x_key is not None:
        print(f"plot  {plot(rows, x_key, y_keys, args.plot)}")
    return 0 if failed == 0 else 1


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rpp", description="RPP manipulator control stack (ROS 2 Jazzy)")
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run a scenario over DDS and record a bag")
    run.add_argument("scenario", nargs="?", default=None, help="scenario name or YAML path (default: exp1_joint_pd_step)")
    run.add_argument("--duration", type=float, default=None, help="sim time to run, s (default: the scenario's)")
    run.add_argument("--bag", default=None, help="MCAP file to write (default: runs/<scenario>.mcap)")
    run.add_argument("--set", action="append", metavar="NODE.PARAM=VALUE", help="override a parameter (repeatable)")
    run.add_argument("--in-process", action="store_true", help="run the nodes in this process on one executor")
    run.add_argument("--timeout", type=float, default=None, metavar="S",
                     help="wall seconds the whole run may take (default: from the duration and mode)")
    run.add_argument("--from-bag", default=None, metavar="BAG",
                     help="run again the scenario a bag recorded (with its overrides; --set and --duration apply on top)")
    run.add_argument("--domain-id", default=None, metavar="N",
                     help="ROS domain of the run (default: ROS_DOMAIN_ID if set, else a free one, leased)")
    run.add_argument("--json", action="store_true", help="print the summary as JSON")
    run.set_defaults(func=cmd_run)
    model = sub.add_parser("model", help="print the kinematic and dynamic model at a state (HW1-HW5)")
    model.add_argument("--q", nargs=3, type=float, default=[0.0, 0.0, 0.0], metavar=("THETA1", "D2", "D3"),
                       help="joint positions: rad, m, m (default 0 0 0)")
    model.add_argument("--qdot", nargs=3, type=float, default=[0.0, 0.0, 0.0], metavar=("DTHETA1", "DD2", "DD3"),
                       help="joint velocities: rad/s, m/s, m/s (default 0 0 0)")
    model.add_argument("--robot", default=None, help="robot parameter YAML (default: config/robot.yaml)")
    model.add_argument("--base-parameters", action="store_true",
                       help="also print the identifiable (base) parameter combinations of the regressor (report 5.10)")
    model.set_defaults(func=cmd_model)
    scen = sub.add_parser("scenarios", help="list the built-in scenarios")
    scen.set_defaults(func=cmd_scenarios)
    from .figures import add_figures_arguments, figures_command
    from .plots import add_plot_arguments, plot_command

    from rpp_msgs_py import bag_info, player_node

    bag = sub.add_parser("bag", help="look into a bag: info, recover")
    bag_sub = bag.add_subparsers(dest="bag_command", required=True)
    info = bag_sub.add_parser("info", help="what ros2 bag info prints, plus the scenario and controllers that ran")
    bag_info.add_arguments(info)
    info.set_defaults(func=bag_info.run)
    recover = bag_sub.add_parser("recover", help="rewrite the complete chunks of a cut-short bag into a valid one")
    bag_info.add_recover_arguments(recover)
    recover.set_defaults(func=bag_info.run_recover)
    replay = sub.add_parser("replay", help="play a bag back on the graph (ros2 bag play), or --check a controller "
                            "against it")
    # rpp_replay's own parser in its place, so that --ros-args sections go to rclpy here too
    replay = sub.choices["replay"] = player_node.ReplayArgumentParser(prog=replay.prog,
                                                                      description=player_node.DESCRIPTION)
    player_node.add_arguments(replay)
    replay.set_defaults(func=player_node.run)
    plot = sub.add_parser("plot", help="the report's figure grid for a run's bag (PNG, SVG or PDF)")
    add_plot_arguments(plot)
    plot.set_defaults(func=plot_command)
    figures = sub.add_parser("figures", help="run every built-in scenario of the report and plot each, with an index")
    add_figures_arguments(figures)
    figures.set_defaults(func=figures_command)
    add_sweep_command(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from rpp_msgs_py.dds import DomainUnavailable

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError, DomainUnavailable) as exc:
        print(f"rpp: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
