"""Every test runs with localhost-only DDS discovery and leased ROS domains."""

import os

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

pytest_plugins = ["rpp_control.pytest_plugin"]
