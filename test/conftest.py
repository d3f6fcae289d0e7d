"""Every test runs with localhost-only DDS discovery and leased ROS domains."""

import os
from typing import Iterator

import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

from rpp_msgs_py.dds import DomainLease  # noqa: E402

pytest_plugins = ["rpp_control.pytest_plugin"]


@pytest.fixture
def domain(monkeypatch: pytest.MonkeyPatch) -> Iterator[int]:
    """A ROS domain of this test's own, with discovery on localhost only."""
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.delenv("ROS_STATIC_PEERS", raising=False)
    with DomainLease() as domain_id:
        yield domain_id
