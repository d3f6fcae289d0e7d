"""Keeping DDS on this machine and runs apart from each other, and the middleware's settings.

Every process the project starts (tests, CI, ``rpp run``, benchmarks) runs with
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a ROS domain id of its own, leased
here through an exclusive file lock so that parallel test workers and concurrent
runs never share a domain. A user who wants several hosts sets the variables
themselves and passes ``--domain-id``/``--discovery-range``.

The project's processes also load :data:`FASTDDS_PROFILES` (one writer timing that
saves the 1 kHz streams a wake-up per sample; see the file) unless the user points
``FASTRTPS_DEFAULT_PROFILES_FILE`` at a profile of their own.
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
    project's Fast DDS profile, each unless the user set it explicitly."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault(PROFILES_VARIABLE, str(FASTDDS_PROFILES))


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
