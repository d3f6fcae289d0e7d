"""Keeping DDS on this machine and runs apart from each other.

Every process the project starts (tests, CI, ``rpp run``, benchmarks) runs with
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a ROS domain id of its own, leased
here through an exclusive file lock so that parallel test workers and concurrent
runs never share a domain. A user who wants several hosts sets the variables
themselves and passes ``--domain-id``/``--discovery-range``.
"""

from __future__ import annotations

import fcntl
import os
import tempfile
from pathlib import Path

#: Domain ids the leases hand out. FastDDS maps ids up to 101 to distinct port
#: ranges on Linux; 0 (the default everybody else uses) is left alone.
LEASE_RANGE = range(30, 101)
_LOCK_DIR = Path(tempfile.gettempdir()) / "rpp_control_domains"


def localhost_env(domain_id: int, base: dict[str, str] | None = None) -> dict[str, str]:
    """An environment for a child process: ``base`` (default: this one) with
    discovery restricted to localhost and the given domain id."""
    env = dict(os.environ if base is None else base)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(int(domain_id))
    env.pop("ROS_STATIC_PEERS", None)
    env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    return env


def restrict_to_localhost() -> None:
    """Set localhost-only discovery in this process before rclpy is initialised,
    unless the user chose a range explicitly."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


class DomainLease:
    """An exclusively held ROS domain id, released on :meth:`release` or exit.

    Usage: ``with DomainLease() as domain_id: ...``. Raises ``RuntimeError`` when
    every id of :data:`LEASE_RANGE` is held by another process.
    """

    def __init__(self) -> None:
        self.domain_id: int | None = None
        self._fd: int | None = None

    def acquire(self) -> int:
        _LOCK_DIR.mkdir(parents=True, exist_ok=True)
        start = os.getpid() % len(LEASE_RANGE)
        for k in range(len(LEASE_RANGE)):
            candidate = LEASE_RANGE[(start + k) % len(LEASE_RANGE)]
            fd = os.open(_LOCK_DIR / f"{candidate}.lock", os.O_CREAT | os.O_RDWR, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                os.close(fd)
                continue
            self._fd, self.domain_id = fd, candidate
            return candidate
        raise RuntimeError(f"no free ROS domain id in {LEASE_RANGE.start}..{LEASE_RANGE.stop - 1}")

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = self.domain_id = None

    def __enter__(self) -> int:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()
