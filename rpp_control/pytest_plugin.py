"""pytest fixtures for testing controllers and scenarios with the launch-free harness.

Enable in a ``conftest.py`` with ``pytest_plugins = ["rpp_control.pytest_plugin"]``.

- ``rpp_harness``: a :class:`~rpp_control.harness.Harness` on a ROS domain of its own
  (localhost-only discovery), its bags under the test's ``tmp_path``.
- ``ros_context``: a bare rclpy context on a leased domain, for tests that build
  their own nodes; yields ``(context, domain_id)``.

Tests using them can run in parallel (pytest-xdist): every fixture leases its own domain.
"""

from __future__ import annotations

from typing import Iterator

import pytest
import rclpy

from rpp_msgs_py.dds import DomainLease, configure_middleware

from .harness import Harness

configure_middleware()


@pytest.fixture
def rpp_harness(tmp_path) -> Iterator[Harness]:
    harness = Harness(workdir=tmp_path)
    try:
        yield harness
    finally:
        harness.close()


@pytest.fixture
def ros_context() -> Iterator[tuple[rclpy.context.Context, int]]:
    with DomainLease() as domain_id:
        context = rclpy.context.Context()
        rclpy.init(context=context, domain_id=domain_id)
        try:
            yield context, domain_id
        finally:
            context.try_shutdown()
