"""Keeping DDS on this machine and runs apart from each other, and the middleware's settings.

Every process the project starts (tests, CI, ``rpp run``, benchmarks) runs with
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a ROS domain id of its own, leased
here through an exclusive file lock so that parallel test workers and concurrent
runs never share a domain. ``rpp run`` uses the user's ``ROS_DOMAIN_ID`` (or
``--domain-id``) when set, so that a run can be watched from another terminal; that
id is locked too when it is free, so that no test leases it meanwhile (when it is held,
e.g. by the test that leased it and started ``rpp run`` on it, the run shares it; a second
simulator on a domain is refused by ``rpp_sim`` itself). A user who wants several hosts
sets ``ROS_AUTOMATIC_DISCOVERY_RANGE`` themselves.

:func:`configure_middleware`, which every node's ``main`` calls first, also makes a
start-up configuration error (an unknown or invalid parameter, an ``--ros-args`` rule
rcl cannot parse) one line on stderr, ``<program>: error: ...``, instead of a
traceback; the exit code stays Python's for an uncaught exception, 1.

The project's processes also load :data:`FASTDDS_PROFILES` (one writer timing that
saves the 1 kHz streams a wake-up per sample; see the file) unless the user points
``FASTRTPS_DEFAULT_PROFILES_FILE`` at a profile of their own.
"""

from __future__ import annotations

import fcntl
import os
import re
import sys
import tempfile
from pathlib import Path
from types import TracebackType

#: Domain ids the leases hand out. FastDDS maps ids up to 101 to distinct port
#: ranges on Linux; 0 (the default everybody else uses) is left alone.
LEASE_RANGE = range(30, 101)
#: Domain ids a user may choose (Fast DDS on Linux: ports of ids above 232 overflow).
DOMAIN_IDS = range(0, 233)
_LOCK_DIR = Path(tempfile.gettempdir()) / "rpp_control_domains"
#: The project's Fast DDS XML profile, and the variable Fast DDS 2.x (Jazzy) reads it from.
FASTDDS_PROFILES = Path(__file__).resolve().with_name("fastdds_profiles.xml")
PROFILES_VARIABLE = "FASTRTPS_DEFAULT_PROFILES_FILE"


def localhost_env(domain_id: int, base: dict[str, str] | None = None) -> dict[str, str]:
    """An environment for a child process: ``base`` (default: this one) with
    discovery restricted to localhost, the given domain id and, unless ``base`` names
    one, the project's Fast DDS profile."""
    env = dict(os.environ if base is None else base)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(int(domain_id))
    env.pop("ROS_STATIC_PEERS", None)
    env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    env.setdefault(PROFILES_VARIABLE, str(FASTDDS_PROFILES))
    return env


def configure_middleware() -> None:
    """Before rclpy is initialised in this process: localhost-only discovery and the
    project's Fast DDS profile, each unless the user set it explicitly; and start-up
    configuration errors reported in one line (see :func:`startup_error_message`)."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault(PROFILES_VARIABLE, str(FASTDDS_PROFILES))
    if not getattr(sys.excepthook, "_rpp_startup_errors", False):
        sys.excepthook = _one_line_startup_errors(sys.excepthook)
    stop_with_parent()


#: Set by the harness for the node processes it starts: the pid they must not outlive.
PARENT_VARIABLE = "RPP_STOP_WITH_PARENT"


def stop_with_parent() -> None:
    """A node started by the harness (``RPP_STOP_WITH_PARENT`` = its pid) gets SIGINT when
    that process dies, however it dies (SIGKILL included): it stops as on Ctrl-C, the
    recorder closing its bag, and no node outlives its run. Linux's PR_SET_PDEATHSIG;
    elsewhere, or when the variable is unset, nothing changes."""
    parent = os.environ.pop(PARENT_VARIABLE, "")
    if not parent or not sys.platform.startswith("linux"):
        return
    import ctypes
    import ctypes.util
    import signal

    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    pr_set_pdeathsig = 1
    libc.prctl(pr_set_pdeathsig, int(signal.SIGINT), 0, 0, 0)
    if os.getppid() != int(parent):          # it died before the setting took effect
        os.kill(os.getpid(), signal.SIGINT)


def startup_error_message(exc: BaseException) -> str | None:
    """One line for an exception that means "this node is configured wrongly" (None for
    any other, which keeps its traceback): a parameter refused at construction (the
    nodes' :class:`~rpp_msgs_py.params.ParameterError`, rclpy's ParameterException) or an
    ``--ros-args`` rule or params file that rcl cannot parse (rclpy.init's RCLError)."""
    from rpp_msgs_py.params import ParameterError

    if isinstance(exc, ParameterError):
        return str(exc)
    names = {c.__name__ for c in type(exc).__mro__}
    if "ParameterException" in names:          # rclpy.exceptions: a declaration refused
        return str(exc)
    if "RCLError" in names:
        text = str(exc)
        if not re.search(r"pars|argument", text, re.IGNORECASE):
            return None
        text = re.sub(r", at (/|\.)\S*:\d+", "", text)            # rcl's source locations
        text = text.removeprefix("failed to initialize rcl: ")
        rule = re.search(r"parameter override rule: '(?:-p|--param) ([^:=']+):=", text)
        if "Sequence should be of same type" in text:
            text += " (rcl refuses a list mixing integers and floats: write 0.0, not 0)"
        return (f"--ros-args -p {rule.group(1)}: " if rule else "") + " ".join(text.split())
    return None


def _one_line_startup_errors(previous):  # type: ignore[no-untyped-def]
    def hook(kind: type[BaseException], exc: BaseException, tb: TracebackType | None) -> None:
        message = startup_error_message(exc)
        if message is None:
            previous(kind, exc, tb)
            return
        print(f"{Path(sys.argv[0]).name or 'python'}: error: {message}", file=sys.stderr, flush=True)

    hook._rpp_startup_errors = True  # type: ignore[attr-defined]
    return hook


class DomainUnavailable(RuntimeError):
    """No id of :data:`LEASE_RANGE` is free."""


def domain_id_from(value: str | int, source: str) -> int:
    """A ROS domain id given by the user (``ROS_DOMAIN_ID``, ``--domain-id``), checked."""
    try:
        domain_id = int(value)
    except (TypeError, ValueError):
        raise ValueError(f"{source} must be an integer in {DOMAIN_IDS.start}..{DOMAIN_IDS.stop - 1}, "
                         f"got {value!r}") from None
    if domain_id not in DOMAIN_IDS:
        raise ValueError(f"{source} must be in {DOMAIN_IDS.start}..{DOMAIN_IDS.stop - 1}, got {domain_id}")
    return domain_id


class DomainLease:
    """An exclusively held ROS domain id, released on :meth:`release` or exit.

    Usage: ``with DomainLease() as domain_id: ...``. Raises :class:`DomainUnavailable`
    (a RuntimeError) when every id of :data:`LEASE_RANGE` is held by another process.
    ``acquire(domain_id)`` takes a given id: held exclusively if it is free, shared
    (``exclusive`` False) if another process holds it.
    """

    def __init__(self) -> None:
        self.domain_id: int | None = None
        self.exclusive = False
        self._fd: int | None = None

    def _try(self, candidate: int) -> bool:
        fd = os.open(_LOCK_DIR / f"{candidate}.lock", os.O_CREAT | os.O_RDWR, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            return False
        self._fd, self.domain_id, self.exclusive = fd, candidate, True
        return True

    def acquire(self, domain_id: int | None = None) -> int:
        """Lease a free id of :data:`LEASE_RANGE`, or take ``domain_id`` (any valid id:
        exclusively if no other process holds it, else shared)."""
        _LOCK_DIR.mkdir(parents=True, exist_ok=True)
        if domain_id is not None:
            domain_id = domain_id_from(domain_id, "the ROS domain id")
            if not self._try(domain_id):
                self.domain_id, self.exclusive = domain_id, False
            return domain_id
        start = os.getpid() % len(LEASE_RANGE)
        for k in range(len(LEASE_RANGE)):
            candidate = LEASE_RANGE[(start + k) % len(LEASE_RANGE)]
            if self._try(candidate):
                return candidate
        raise DomainUnavailable(f"no free ROS domain id in {LEASE_RANGE.start}..{LEASE_RANGE.stop - 1}")

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
        self._fd = self.domain_id = None
        self.exclusive = False

    def __enter__(self) -> int:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()
