"""``rpp figures [SCENARIO ...] [--out DIR] [--jobs N] [--duration-scale F]``: run the report's
experiments and write one figure each, plus ``index.md``.

Every built-in scenario (:func:`~rpp_control.scenario.available_scenarios`, or those named)
runs in a worker of a :class:`concurrent.futures.ProcessPoolExecutor` (spawned processes,
``--jobs`` of them, default ``os.cpu_count()``), each run on a :class:`~rpp_control.harness.Harness`
of its own (its own leased ROS domain, localhost-only discovery, the nodes in the worker's
process); the worker plots the bag (:func:`rpp_control.plots.plot_run`) and returns the
headline numbers. One line is printed per finished run: ``[3/29] exp9_operational_pd_gravity
done in 4.1 s``.

``index.md`` lists each experiment with the report's figure number, **parsed from the
scenario file's header comment** (``# Report experiment 14 (section 5.5, figure 13, 14): ...``;
"text" where the report states the result without a figure, "beyond the report" for the
project's own scenarios), a relative link to the figure, the measured headline numbers (final
and max |error|; for a joint PD without gravity compensation, or with g(q_d), the steady offset
next to the balance K_P (q_d - q) = g(q) - g_c; for interaction runs the rest along the wall
normal and the contact force, next to :func:`rpp_control.rest_points.predict_run`'s analytic
prediction, and for force laws (P against PI) the force error f_d - h_e; for the adaptive link
the final estimate next to the true values) and the report's statement: what the scenario
file's header comment says the report concludes (:func:`report_statement`).
``--duration-scale`` shortens every run (for tests); the predictions are for the shortened
run's reference, and a shortened run has not settled.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import re
import sys
import time
import traceback
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any, cast

import numpy as np

INDEX = "index.md"
NODE_LOGGERS = ("rpp_sim", "rpp_controller", "rpp_admittance", "rpp_recorder")


# --- the report's figure numbers, from the scenario files ----------------------------------------

def header_comment(path: str | Path) -> str:
    """The comment block at the top of a scenario file, as one line of text."""
    lines = []
    for line in Path(path).read_text().splitlines():
        if not line.startswith("#"):
            break
        lines.append(line.lstrip("#").strip())
    return " ".join(lines)


_REPORT = re.compile(r"Report experiment (?P<exp>\w+) \(section (?P<section>[\d.]+),\s*(?P<where>[^)]*)\)")


def report_reference(path: str | Path) -> dict[str, str]:
    """What the scenario file's header says of the report: ``experiment`` ("14"), ``section``
    ("5.5") and ``figure`` ("13, 14", "24-26", "11 (p. 18)", "text after figure 6",
    "beyond the report"); "—" for what it does not say."""
    header = header_comment(path)
    m = _REPORT.search(header)
    if m is None:
        where = "beyond the report" if re.search(r"beyond the report", header, re.I) else "—"
        return {"experiment": "—", "section": "—", "figure": where}
    where = m.group("where").strip()
    fig = re.fullmatch(r"figures? (.+)", where)
    if fig:
        figure = re.sub(r" on (p\. ?\d+)", r" (\1)", fig.group(1))
    else:                                     # a result the report states in its text
        figure = where if where.startswith("text") else f"text ({where})"
    return {"experiment": m.group("exp"), "section": m.group("section"), "figure": figure}


def report_statement(path: str | Path) -> str:
    """What the scenario file's header comment says the report concludes: the comment
    without its reference ("Report experiment 2 (section 5.1.1, figure 2):", "Beyond the
    report:"), e.g. "the same PD without gravity compensation: a steady-state offset where
    Kp (q_d - q) = g(q) ..."."""
    header = header_comment(path)
    m = _REPORT.search(header)
    if m is not None:
        header = header[m.end():]
    else:
        header = re.sub(r"^\s*beyond the report\b", "", header, flags=re.I)
    statement = header.lstrip(" ,:;").strip()
    return statement[:1].upper() + statement[1:]


def _scenario_path(name: str) -> Path:
    from .scenario import scenario_dir

    path = Path(name)
    return path if path.is_file() else scenario_dir() / f"{name}.yaml"


def _order(name: str) -> tuple:
    m = re.match(r"exp(\d+)([a-z]*)_", name)
    return (0, int(m.group(1)), m.group(2), name) if m else (1, 0, "", name)


# --- headline numbers ----------------------------------------------------------------------------

def _vec(values: Any, digits: int = 3) -> str:
    return "(" + ", ".join(f"{float(v):.{digits}g}" for v in np.asarray(values).reshape(-1)) + ")"


def headline(run: Any) -> dict[str, Any]:
    """The numbers ``index.md`` shows for a run (:class:`~rpp_control.plots.RunData`): final
    and max |error| per axis of the law's space, max |torque|; ``steady_offset`` (a joint PD
    regulating without gravity compensation or with g(q_d): the final q_d - q and the balance
    :func:`predicted_steady_offset`); ``rest`` (interaction: measured and predicted position
    along the wall normal and contact force); ``force_error`` (force and parallel laws: f_d -
    h_e along the wall normal, measured and predicted: what tells P from PI); ``pi_hat``
    (adaptive link: final estimate and true values). Text versions are under
    ``measured``/``predicted``."""
    from .plots import FORCE_LAWS, predicted_rest, true_link_parameters

    err = np.abs(run.signals["controller_error"]["position"])
    tau = np.abs(run.signals["joint_states"]["effort"])
    units = ", ".join(run.unit(j) for j in run.joint_names) if run.space == "joint" else "m"
    out: dict[str, Any] = {"space": run.space, "error_units": units}
    measured, predicted = [], []
    if err.size:
        out["final_error"] = err[-1].tolist()
        out["max_error"] = err.max(axis=0).tolist()
        measured.append(f"final |e| {_vec(err[-1])} {units}; max |e| {_vec(err.max(axis=0))} {units}")
    if tau.size:
        out["max_torque"] = tau.max(axis=0).tolist()
    offset = predicted_steady_offset(run)
    if offset is not None and err.size:
        final = run.signals["controller_error"]["position"][-1]
        out["steady_offset"] = {"measured": final.tolist(), "predicted": offset.tolist()}
        measured.append(f"steady offset q_d - q {_vec(final)} {units}")
        predicted.append(f"steady offset {_vec(offset)} {units} (K_P (q_d - q) = g(q) - g_c)")
    rest = predicted_rest(run)
    q = run.signals["joint_states"]["position"]
    if rest is not None and len(q):
        from rpp_sim.model import RppModel, load_model

        from .rest_points import AXES

        i = AXES[rest.axis]
        model = cast(RppModel, load_model("rpp", run.param("rpp_sim", "robot_parameters_file") or None))
        force = run.signals["contact_wrench"]["force"]
        x_end = float(model.ee_position(q[-1])[i])
        f_end = float(force[-1, i]) if len(force) else 0.0
        out["rest"] = {"axis": rest.axis, "law": rest.law, "position": x_end, "force": f_end,
                       "predicted_position": float(rest.position), "predicted_force": float(rest.force)}
        measured.append(f"rest {rest.axis} = {x_end:.6f} m, h_e = {f_end:.4g} N")
        predicted.append(f"rest {rest.axis} = {rest.position:.6f} m, h_e = {rest.force:.4g} N ({rest.law})")
        if run.law in FORCE_LAWS:
            f_d = np.broadcast_to(np.asarray(run.param("rpp_controller", f"{run.law}.f_d"), dtype=float).reshape(-1),
                                  (3,))[i]
            out["force_error"] = {"f_d": float(f_d), "measured": float(f_d - f_end),
                                  "predicted": float(f_d - rest.force)}
            measured.append(f"force error f_d - h_e = {f_d - f_end:.4g} N")
            predicted.append(f"force error {f_d - rest.force:.4g} N")
    if run.adaptive and run.link and run.state_names:
        state = run.signals["controller_state"]["position"]
        truth = true_link_parameters(run)
        if len(state):
            out["pi_hat"] = dict(zip(run.state_names, state[-1].tolist()))
            measured.append("pi_hat " + ", ".join(f"{n} {v:.4g}" for n, v in out["pi_hat"].items()))
            predicted.append("true " + ", ".join(f"{n} {truth[n]:.4g}" for n in run.state_names if n in truth))
    out["measured"] = "; ".join(measured) or "—"
    out["predicted"] = "; ".join(predicted) or "—"
    return out


def predicted_steady_offset(run: Any) -> np.ndarray | None:
    """The rest error q_d - q of a joint PD regulating to a constant q_d without full gravity
    compensation (``gravity_compensation`` none, the report's experiment 2, or desired, g(q_d)):
    the balance K_P (q_d - q) = g(q) - g_c (g_c = 0 or g(q_d)), solved by fixed-point iteration
    from q = q_d. None for any other run."""
    from rpp_sim.model import load_model

    compensation = run.param("rpp_controller", "joint_pd.gravity_compensation")
    ref = run.signals["controller_reference"]["position"]
    if run.law != "joint_pd" or compensation not in ("none", "desired") or run.space != "joint" or not len(ref) \
            or run.param("rpp_controller", "reference.type") != "step":
        return None
    model = load_model(run.robot, run.param("rpp_sim", "robot_parameters_file") or None)
    q_d = np.asarray(ref[-1], dtype=float)
    kp = np.broadcast_to(np.asarray(run.param("rpp_controller", "joint_pd.kp"), dtype=float).reshape(-1), q_d.shape)
    g_c = model.gravity(q_d) if compensation == "desired" else np.zeros_like(q_d)
    error = np.zeros_like(q_d)
    for _ in range(50):                      # g varies slowly against K_P: converges in a few steps
        error = (model.gravity(q_d - error) - g_c) / kp
    return error


# --- one run (in a worker process) ---------------------------------------------------------------

def run_and_plot(name: str, out_dir: str, duration_scale: float = 1.0, fmt: str = "png", dpi: int = 110,
                 bag_dir: str | None = None, verbose: bool = False) -> dict[str, Any]:
    """Run scenario ``name`` (a built-in name or a path) on a Harness of its own, plot it into
    ``out_dir/<name>.<fmt>``; the result for the index (never raises: a failure is reported).
    Unless ``verbose``, the nodes log warnings and errors only (not their INFO lines)."""
    started = time.monotonic()
    result: dict[str, Any] = {"name": Path(name).stem if name.endswith((".yaml", ".yml")) else name}
    try:
        from .harness import Harness
        from .plots import load_run, plot_loaded, save_figure
        from .scenario import Scenario

        scenario = Scenario.load(name)
        result.update(name=scenario.name, description=scenario.description)
        dt = float(scenario.parameters["rpp_sim"].get("dt", 1e-3))
        duration = max(scenario.duration * duration_scale, 10 * dt)
        result["duration"] = duration
        bag = Path(bag_dir) / f"{scenario.name}.mcap" if bag_dir else None
        with Harness() as harness:
            if not verbose:        # after rclpy.init (which configures logging), before the nodes exist
                import rclpy.logging

                for node in NODE_LOGGERS:
                    rclpy.logging.set_logger_level(node, rclpy.logging.LoggingSeverity.WARN)
            run = harness.run(scenario, duration=duration, bag=bag)
            data = load_run(run.bag, scenario, signals=run.signals)
            fig = plot_loaded(data)
            figure = Path(out_dir) / f"{scenario.name}.{fmt}"
            save_figure(fig, figure, dpi=dpi)
            result.update(status=run.status.get("status", "?"), figure=figure.name, steps=run.steps,
                          real_time_factor=run.summary()["real_time_factor"], **headline(data))
            if bag is not None:
                result["bag"] = str(bag)
    except Exception as exc:
        result.update(status="failed", error=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc())
    result["wall_time"] = time.monotonic() - started
    return result


# --- the index -----------------------------------------------------------------------------------

def _cell(text: Any) -> str:
    return str(text).replace("\n", " ").replace("|", "\\|")


def write_index(out_dir: str | Path, results: list[dict[str, Any]], duration_scale: float = 1.0) -> Path:
    """``index.md`` in ``out_dir``: one row per experiment (see the module docstring)."""
    out = Path(out_dir) / INDEX
    rows = sorted(results, key=lambda r: _order(r["name"]))
    lines = [
        "# The report's experiments, run and plotted",
        "",
        "Written by `rpp figures`" + (f" with `--duration-scale {duration_scale:g}` (runs shortened: the numbers "
                                      "are not the settled ones)" if duration_scale != 1.0 else "") + ". "
        "Report figure numbers are parsed from each scenario file's header comment "
        "(`config/scenarios/*.yaml`); predictions are the analytic rest points of "
        "`rpp_control.rest_points.predict_run` (interaction runs) and the link's true parameters "
        "(adaptive link). Errors are in the law's space (joints, or x, y, z of frame 0).",
        "",
        "| experiment | report figure | figure | measured | predicted | report's statement |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        ref = r.get("reference", {})
        exp = r["name"] + (f" (exp. {ref['experiment']}, section {ref['section']})"
                           if ref.get("experiment", "—") != "—" else "")
        if r.get("status") == "done":
            link = f"[{r['figure']}]({r['figure']})"
            measured = r.get("measured", "—")
        else:
            link = "—"
            measured = f"**{r.get('status', 'failed')}**: {r.get('error', '')}"
        lines.append(f"| {_cell(exp)} | {_cell(ref.get('figure', '—'))} | {link} | {_cell(measured)} | "
                     f"{_cell(r.get('predicted', '—'))} | {_cell(r.get('statement') or r.get('description', ''))} |")
    lines.append("")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines))
    return out


# --- command line --------------------------------------------------------------------------------

def add_figures_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The arguments of ``rpp figures`` (for cli.py's subparser)."""
    parser.add_argument("scenarios", nargs="*", metavar="SCENARIO",
                        help="scenario names or YAML paths (default: every built-in scenario)")
    parser.add_argument("--out", default="figures", help="directory for the figures and index.md (default: figures)")
    parser.add_argument("--jobs", type=int, default=None,
                        help="runs in parallel, each in its own process and ROS domain (default: os.cpu_count())")
    parser.add_argument("--duration-scale", type=float, default=1.0,
                        help="multiply every scenario's duration by this (default 1; e.g. 0.05 for a quick check)")
    parser.add_argument("--format", choices=("png", "svg", "pdf"), default="png", help="figure format (default: png)")
    parser.add_argument("--dpi", type=int, default=110, help="resolution of PNG figures (default: 110)")
    parser.add_argument("--bags", default=None, help="keep the runs' bags in this directory (default: discarded)")
    parser.add_argument("--verbose", action="store_true", help="let the nodes log at INFO level too")
    return parser


def figures_main(argv: list[str]) -> int:
    """``rpp figures``: 0 when every run completed and was plotted, 1 otherwise, 2 for bad arguments."""
    parser = add_figures_arguments(argparse.ArgumentParser(
        prog="rpp figures", description="run the report's experiments and write one figure each plus index.md"))
    return figures_command(parser.parse_args(argv))


def figures_command(args: argparse.Namespace) -> int:
    """``rpp figures`` on parsed arguments (:func:`add_figures_arguments`): for ``set_defaults(func=...)``."""
    from rpp_msgs_py.dds import configure_middleware

    from .scenario import available_scenarios

    if not args.duration_scale > 0:
        print("rpp figures: error: --duration-scale must be > 0", file=sys.stderr)
        return 2
    jobs = args.jobs if args.jobs is not None else (os.cpu_count() or 1)
    if jobs < 1:
        print("rpp figures: error: --jobs must be >= 1", file=sys.stderr)
        return 2
    names = args.scenarios or available_scenarios()
    missing = [n for n in names if not _scenario_path(n).is_file()]
    if missing:
        print(f"rpp figures: error: no scenario {', '.join(missing)} (built in: {', '.join(available_scenarios())})",
              file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.bags:
        Path(args.bags).mkdir(parents=True, exist_ok=True)
    configure_middleware()          # inherited by the workers: localhost-only discovery
    jobs = min(jobs, len(names))
    print(f"running {len(names)} scenarios, {jobs} at a time; figures in {out}/", flush=True)
    started = time.monotonic()
    results: list[dict[str, Any]] = []
    with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures: dict[Future, str] = {
            pool.submit(run_and_plot, name, str(out), args.duration_scale, args.format, args.dpi, args.bags,
                        args.verbose): name
            for name in names}
        for k, future in enumerate(as_completed(futures), start=1):
            name = futures[future]
            try:
                result = future.result()
            except Exception as exc:             # the worker died (BrokenProcessPool) or could not pickle
                result = {"name": Path(name).stem, "status": "failed", "error": f"{type(exc).__name__}: {exc}",
                          "wall_time": float("nan")}
            result["reference"] = report_reference(_scenario_path(name))
            result["statement"] = report_statement(_scenario_path(name))
            results.append(result)
            if result.get("status") == "done":
                print(f"[{k}/{len(names)}] {result['name']} done in {result['wall_time']:.1f} s", flush=True)
            else:
                reason = str(result.get("error", result.get("status"))).splitlines()[0][:200]
                print(f"[{k}/{len(names)}] {result['name']} FAILED in {result['wall_time']:.1f} s: {reason}",
                      flush=True)
    index = write_index(out, results, args.duration_scale)
    failed = [r["name"] for r in results if r.get("status") != "done"]
    print(f"{len(results) - len(failed)}/{len(results)} runs plotted in {time.monotonic() - started:.1f} s; "
          f"index: {index}" + (f"; failed: {', '.join(failed)}" if failed else ""), flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(figures_main(sys.argv[1:]))
