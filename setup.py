"""ament_python package rpp_control: installs with colcon (ROS 2 Jazzy from apt) or pip (PyPI wheels)."""

from glob import glob

from setuptools import setup

PACKAGE = "rpp_control"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=["rpp_control", "rpp_control.laws", "rpp_sim", "rpp_msgs_py"],
    package_data={"rpp_msgs_py": ["fastdds_profiles.xml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml") + glob("config/*.urdf")),
        (f"share/{PACKAGE}/config/scenarios", glob("config/scenarios/*.yaml")),
    ],
    install_requires=["setuptools", "numpy", "scipy", "pyyaml", "pin", "mcap", "mcap-ros2-support", "matplotlib"],
    extras_require={"test": ["pytest", "rosbags"]},
    zip_safe=False,
    maintainer="rpp_control maintainers",
    maintainer_email="maintainers@rpp-control.invalid",
    description="Control stack for a 3-DoF RPP manipulator on ROS 2 Jazzy",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "rpp = rpp_control.cli:main",
            "rpp_sim = rpp_sim.sim_node:main",
            "rpp_controller = rpp_control.controller_node:main",
            "rpp_admittance = rpp_control.admittance_node:main",
            "rpp_recorder = rpp_msgs_py.recorder_node:main",
            "rpp_replay = rpp_msgs_py.player_node:main",
        ],
    },
)
