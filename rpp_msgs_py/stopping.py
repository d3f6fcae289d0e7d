"""SIGINT and SIGTERM as a request to stop, for the node processes' main loops (issue 11,
"Stopping a run"). rclpy's own signal handlers shut the context down from another thread at
any moment, under a publish or a wait set being built: real-time runs then ended with an
RCLError traceback (rarely a segmentation fault) on Ctrl-C, and a signal during a node's
imports or construction with a KeyboardInterrupt traceback. Here a signal only sets a flag;
the loop stops at its next turn, destroys the node and shuts rclpy down from the main
thread, exit code 0. This module imports nothing heavy, so that a node module run as
``python -m`` can call :func:`catch_early_signals` before its own imports."""

from __future__ import annotations

import signal
from typing import Any, Callable

#: Signals that came before :class:`StopRequest` was made (during the imports).
_EARLY_SIGNALS: list[int] = []
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def catch_early_signals() -> None:
    """Record SIGINT / SIGTERM from now on (the imports take seconds on a loaded machine):
    :func:`run_node` then stops at once, cleanly, instead of a KeyboardInterrupt traceback."""
    for signum in STOP_SIGNALS:
        signal.signal(signum, lambda sig, frame: _EARLY_SIGNALS.append(sig))


class StopRequest:
    """The handler of SIGINT and SIGTERM while a node runs: ``requested`` becomes true, no
    exception is thrown into whatever runs. Repeated signals change nothing (``rpp run`` on
    Ctrl-C: the terminal's SIGINT, then the harness's). The previous handlers come back with
    :meth:`restore`."""

    def __init__(self) -> None:
        self.requested = bool(_EARLY_SIGNALS)
        self._previous = {sig: signal.signal(sig, self) for sig in STOP_SIGNALS}

    def __call__(self, signum: int, frame: object) -> None:
        self.requested = True

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous = {}


def spin_until_stopped(node: Any, executor: Any, stop: StopRequest) -> int:
    """The default loop: spin until a stop request or an external shutdown; exit code 0."""
    while not stop.requested and node.context.ok():
        executor.spin_once(timeout_sec=0.1)
    return 0


def _freeze_start_up_objects() -> None:
    """Collect once, then keep what the start-up made (modules, the node, its model) out of
    the garbage collector's later sweeps: a full collection over them stalls a 1 kHz loop for
    about a millisecond, which in real time is a late command."""
    import gc

    gc.collect()
    gc.freeze()


def run_node(argv: list[str] | None, make_node: Callable[[], Any], make_executor: Callable[[Any], Any],
             loop: Callable[[Any, Any, StopRequest], int] = spin_until_stopped) -> int:
    """A node process's ``main``: the project's middleware settings, rclpy without its signal
    handlers, the node and its executor, then ``loop`` until it returns the exit code or a
    signal stops it (exit 0). An exception raised while a signal or an external shutdown is
    under way is that shutdown, not an error; any other goes on (a start-up configuration
    error becomes one line: :func:`rpp_msgs_py.dds.configure_middleware`)."""
    stop = StopRequest()       # first, so that a signal during the start-up is a clean stop too
    if stop.requested:
        stop.restore()
        return 0
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.signals import SignalHandlerOptions

    from . import dds

    dds.configure_middleware()
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    node = executor = None
    code = 0
    try:
        node = make_node()
        executor = make_executor(node)
        executor.add_node(node)
        _freeze_start_up_objects()
        code = loop(node, executor, stop)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if rclpy.ok() and not stop.requested:
            raise
    finally:
        if executor is not None:
            executor.shutdown(timeout_sec=0)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        stop.restore()
    return code
