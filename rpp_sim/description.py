"""Robot descriptions: the RPP arm's parameters and the URDF generated from them.

One source of truth: ``config/robot.yaml`` holds the numbers of
``reference/robot.md``; :func:`rpp_urdf` turns a :class:`RppParameters` into the
URDF that Pinocchio loads. ``config/rpp.urdf`` is that output, checked in for
users and tools (Foxglove, RViz) and tested to match. Variants (the report's
experiment 7: the controller believes m1 and m3 are doubled) are built in code
with :meth:`RppParameters.with_mass_scale`, never by editing files.

Frames (report section 2.1): ``base_link`` is frame b (z up); ``frame0`` is DH
frame 0, b rotated +90 deg about x and raised by l0; ``link1..link3`` are the
moving bodies (each joint moves along or about the +z axis of its child body's
frame); ``frame1..frame3`` are the DH frames; ``ee`` is frame e (= frame 3).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

JOINT_NAMES: tuple[str, str, str] = ("theta1", "d2", "d3")

#: The package's ``config/`` directory (source tree or installed share/).
CONFIG_DIR = Path(os.environ.get("RPP_CONFIG_DIR", Path(__file__).resolve().parent.parent / "config"))


def config_dir() -> Path:
    """Where the robot descriptions and scenarios live: the source tree's ``config/``
    (or ``$RPP_CONFIG_DIR``); else the installed share directory, found through the
    ament index (colcon, ``ros2 run``) or under ``sys.prefix`` (pip into a venv)."""
    if (CONFIG_DIR / "robot.yaml").is_file():
        return CONFIG_DIR
    try:
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory("rpp_control")) / "config"
    except Exception:  # noqa: BLE001 - not found through the index: try the venv's share/
        return Path(sys.prefix) / "share" / "rpp_control" / "config"


def _vec3(values: object, name: str) -> tuple[float, float, float]:
    arr = np.asarray(values, dtype=float).reshape(-1)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be 3 finite numbers (theta1, d2, d3), got {values!r}")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


@dataclass(frozen=True)
class RppParameters:
    """Geometry, inertial data, limits and friction of the RPP arm (SI units).

    Inertias follow from the solids (robot.md): link 1 a cylinder of radius r1,
    links 2 and 3 square prisms of side b2, b3; ``fv``/``fs`` are the viscous and
    Coulomb friction of section 4.3, per joint. ``effort_max`` is each actuator's
    peak effort (theta1 N m, d2 N, d3 N), the URDF's ``<limit effort>``: the simulator
    saturates to it unless told otherwise (rpp_sim ``torque_limit``).
    """

    l0: float = 0.40
    l1: float = 0.40
    r1: float = 0.02
    l2: float = 0.46
    b2: float = 0.03
    l3: float = 0.15
    b3: float = 0.01
    m1: float = 1.3565
    m2: float = 1.1178
    m3: float = 0.0405
    g: float = 9.81
    q_min: tuple[float, float, float] = (-3.14, -0.40, -0.15)
    q_max: tuple[float, float, float] = (3.14, 0.00, 0.15)
    fv: tuple[float, float, float] = (0.0, 0.0, 0.0)
    fs: tuple[float, float, float] = (0.0, 0.0, 0.0)
    effort_max: tuple[float, float, float] = (20.0, 20.0, 10.0)

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, tuple) or field.name in ("q_min", "q_max", "fv", "fs", "effort_max"):
                object.__setattr__(self, field.name, _vec3(value, field.name))
            else:
                value = float(value)
                if not math.isfinite(value) or value <= 0.0:
                    raise ValueError(f"robot parameter {field.name} must be a positive finite number, got {value!r}")
                object.__setattr__(self, field.name, value)
        if any(lo >= hi for lo, hi in zip(self.q_min, self.q_max)):
            raise ValueError(f"joint limits need q_min < q_max, got q_min={self.q_min} q_max={self.q_max}")
        if min(self.fv) < 0 or min(self.fs) < 0:
            raise ValueError("friction coefficients fv, fs must be >= 0")
        if min(self.effort_max) <= 0:
            raise ValueError(f"effort_max must be > 0 per joint (N m, N, N), got {self.effort_max}")
        if self.l1 + self.l3 + self.q_min[2] <= 0:
            raise ValueError("l1 + l3 + d3_min must be > 0: the arm would pass through joint 1's axis")

    @classmethod
    def from_yaml(cls, path: str | Path | None = None) -> "RppParameters":
        """Load from a YAML mapping of field names (default ``config/robot.yaml``).
        Unknown keys are an error, so a misspelt parameter cannot be silently ignored."""
        path = Path(path) if path is not None else config_dir() / "robot.yaml"
        data = yaml.safe_load(path.read_text()) or {}
        return cls.from_mapping(data, source=str(path))

    @classmethod
    def from_mapping(cls, data: dict, source: str = "robot parameters") -> "RppParameters":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"{source}: unknown keys {unknown}; known keys are {sorted(known)}")
        return cls(**data)

    def with_mass_scale(self, scale: tuple[float, float, float] | np.ndarray) -> "RppParameters":
        """The same arm with link masses multiplied by ``scale`` (and so their inertias,
        as for a denser material): the model a mis-identified controller believes."""
        s = _vec3(scale, "mass scale")
        if min(s) <= 0:
            raise ValueError(f"mass scale must be positive, got {s}")
        return dataclasses.replace(self, m1=self.m1 * s[0], m2=self.m2 * s[1], m3=self.m3 * s[2])

    # --- solids (robot.md, "Inertias about each centre of mass") ---------------
    def link_inertials(self) -> list[tuple[float, np.ndarray, np.ndarray]]:
        """(mass, centre of mass, inertia tensor about the CoM) of each link, both
        expressed in that link's body frame (``link1..link3``)."""
        cyl_axial = self.m1 * self.r1**2 / 2.0
        cyl_trans = self.m1 * (3.0 * self.r1**2 + self.l1**2) / 12.0
        # link 1: cylinder along x1, CoM l1/2 from joint 1's axis (-l1/2 along x1 from frame 1).
        i1 = np.diag([cyl_axial, cyl_trans, cyl_trans])
        c1 = np.array([self.l1 / 2.0, 0.0, 0.0])
        # link 2: beam along joint 2's axis (z of link2), CoM at +l2/2 along y2 = l2/2 up z.
        i2 = np.diag([self.m2 * (self.b2**2 + self.l2**2) / 12.0] * 2 + [self.m2 * 2.0 * self.b2**2 / 12.0])
        c2 = np.array([0.0, 0.0, self.l2 / 2.0])
        # link 3: beam along joint 3's axis (z of link3), CoM at -l3/2 along z3 = l3/2 up z.
        i3 = np.diag([self.m3 * (self.b3**2 + self.l3**2) / 12.0] * 2 + [self.m3 * 2.0 * self.b3**2 / 12.0])
        c3 = np.array([0.0, 0.0, self.l3 / 2.0])
        return [(self.m1, c1, i1), (self.m2, c2, i2), (self.m3, c3, i3)]


@dataclass(frozen=True)
class Link1DofParameters:
    """The 1-DoF link of the adaptive experiment (section 5.10): I qdd + F qd + m g d sin q = tau.
    ``effort_max`` (N m) is its actuator's peak torque, the URDF's ``<limit effort>``."""

    inertia: float = 0.1
    viscous: float = 0.2
    mass: float = 1.0
    com_distance: float = 0.2
    g: float = 9.81
    effort_max: float = 10.0

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = float(getattr(self, field.name))
            if not math.isfinite(value) or value < 0.0 or (value == 0.0 and field.name != "viscous"):
                raise ValueError(f"link parameter {field.name} must be a positive finite number, got {value!r}")
            object.__setattr__(self, field.name, value)
        if self.inertia <= self.mass * self.com_distance**2:
            raise ValueError("inertia about the axis must exceed m d^2 (a body's own inertia is positive)")

    @classmethod
    def from_yaml(cls, path: str | Path | None = None) -> "Link1DofParameters":
        path = Path(path) if path is not None else config_dir() / "link1dof.yaml"
        data = yaml.safe_load(path.read_text()) or {}
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"{path}: unknown keys {unknown}; known keys are {sorted(known)}")
        return cls(**data)

    def with_mass_scale(self, scale: tuple[float, ...] | np.ndarray) -> "Link1DofParameters":
        """The same link with its mass and inertia multiplied by ``scale[0]`` (a denser
        material): the model a mis-identified controller believes."""
        s = np.asarray(scale, dtype=float).reshape(-1)
        if s.shape != (1,) or not np.isfinite(s[0]) or s[0] <= 0:
            raise ValueError(f"mass scale of the 1-DoF link must be one positive number, got {list(s)}")
        return dataclasses.replace(self, mass=self.mass * float(s[0]), inertia=self.inertia * float(s[0]))

    @property
    def gravity_coefficient(self) -> float:
        """G = m g d, the amplitude of the gravity torque."""
        return self.mass * self.g * self.com_distance


# --- URDF text ----------------------------------------------------------------
def _f(x: float) -> str:
    return repr(float(x))


def _xyz(v: np.ndarray | tuple[float, ...]) -> str:
    return " ".join(_f(x) for x in v)


def _inertial(mass: float, com: np.ndarray, inertia: np.ndarray) -> str:
    return (
        "    <inertial>\n"
        f'      <origin xyz="{_xyz(com)}" rpy="0 0 0"/>\n'
        f'      <mass value="{_f(mass)}"/>\n'
        f'      <inertia ixx="{_f(inertia[0, 0])}" ixy="0.0" ixz="0.0" '
        f'iyy="{_f(inertia[1, 1])}" iyz="0.0" izz="{_f(inertia[2, 2])}"/>\n'
        "    </inertial>\n"
    )


def _fixed(name: str, parent: str, child: str, xyz: tuple[float, ...], rpy: tuple[float, ...]) -> str:
    return (
        f'  <joint name="{name}" type="fixed">\n'
        f'    <parent link="{parent}"/>\n    <child link="{child}"/>\n'
        f'    <origin xyz="{_xyz(xyz)}" rpy="{_xyz(rpy)}"/>\n'
        "  </joint>\n"
    )


def _moving(name: str, kind: str, parent: str, child: str, xyz: tuple[float, ...], rpy: tuple[float, ...],
            lower: float, upper: float, effort: float, damping: float, friction: float) -> str:
    return (
        f'  <joint name="{name}" type="{kind}">\n'
        f'    <parent link="{parent}"/>\n    <child link="{child}"/>\n'
        f'    <origin xyz="{_xyz(xyz)}" rpy="{_xyz(rpy)}"/>\n'
        '    <axis xyz="0 0 1"/>\n'
        # effort: the actuator's peak (robot.yaml effort_max), saturated to by rpp_sim by default;
        # velocity: nominal (none was given for the arm), the scale of rpp_sim's divergence bound.
        f'    <limit lower="{_f(lower)}" upper="{_f(upper)}" effort="{_f(effort)}" velocity="10.0"/>\n'
        f'    <dynamics damping="{_f(damping)}" friction="{_f(friction)}"/>\n'
        "  </joint>\n"
    )


HALF_PI = math.pi / 2.0


def rpp_urdf(p: RppParameters | None = None) -> str:
    """The URDF of the RPP arm for parameters ``p``.

    DH rows (section 2.1, typos fixed as in robot.md): b-0 (l0, 0, 0, +pi/2);
    0-1 (0, theta1, l1, 0); 1-2 (l2 + d2, -pi/2, 0, -pi/2); 2-3 (l3 + d3, +pi/2, 0, 0).
    Each URDF joint moves along/about +z of its child body; the DH frames are fixed
    frames on the bodies, so that frame_i = body_i * (constant part of row i).
    """
    p = p or RppParameters()
    (m1, c1, i1), (m2, c2, i2), (m3, c3, i3) = p.link_inertials()
    # rpy of Rz(a) Rx(b) as URDF fixed-axis roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll).
    rz_m90_rx_m90 = (-HALF_PI, 0.0, -HALF_PI)
    parts = [
        '<?xml version="1.0"?>\n',
        "<!-- Generated by rpp_sim.description from config/robot.yaml: do not edit by hand. -->\n",
        '<robot name="rpp">\n',
        '  <link name="base_link"/>\n',
        '  <link name="frame0"/>\n',
        _fixed("base_to_frame0", "base_link", "frame0", (0.0, 0.0, p.l0), (HALF_PI, 0.0, 0.0)),
        '  <link name="link1">\n', _inertial(m1, c1, i1), "  </link>\n",
        _moving("theta1", "revolute", "frame0", "link1", (0, 0, 0), (0, 0, 0),
                p.q_min[0], p.q_max[0], p.effort_max[0], p.fv[0], p.fs[0]),
        '  <link name="frame1"/>\n',
        _fixed("link1_to_frame1", "link1", "frame1", (p.l1, 0.0, 0.0), (0, 0, 0)),
        '  <link name="link2">\n', _inertial(m2, c2, i2), "  </link>\n",
        _moving("d2", "prismatic", "link1", "link2", (p.l1, 0.0, 0.0), (0, 0, 0),
                p.q_min[1], p.q_max[1], p.effort_max[1], p.fv[1], p.fs[1]),
        '  <link name="frame2"/>\n',
        _fixed("link2_to_frame2", "link2", "frame2", (0.0, 0.0, p.l2), rz_m90_rx_m90),
        '  <link name="link3">\n', _inertial(m3, c3, i3), "  </link>\n",
        _moving("d3", "prismatic", "link2", "link3", (0.0, 0.0, p.l2), rz_m90_rx_m90,
                p.q_min[2], p.q_max[2], p.effort_max[2], p.fv[2], p.fs[2]),
        '  <link name="frame3"/>\n',
        _fixed("link3_to_frame3", "link3", "frame3", (0.0, 0.0, p.l3), (0.0, 0.0, HALF_PI)),
        '  <link name="ee"/>\n',
        _fixed("frame3_to_ee", "frame3", "ee", (0, 0, 0), (0, 0, 0)),
        "</robot>\n",
    ]
    return "".join(parts)


def link1dof_urdf(p: Link1DofParameters | None = None) -> str:
    """The URDF of the 1-DoF link: joint ``q`` about the horizontal y axis, q = 0
    hanging down, so gravity torque is m g d sin(q) (section 5.10)."""
    p = p or Link1DofParameters()
    i_com = p.inertia - p.mass * p.com_distance**2
    com = np.array([0.0, 0.0, -p.com_distance])
    return "".join([
        '<?xml version="1.0"?>\n',
        "<!-- Generated by rpp_sim.description from config/link1dof.yaml: do not edit by hand. -->\n",
        '<robot name="link1dof">\n',
        '  <link name="base_link"/>\n',
        '  <link name="link">\n', _inertial(p.mass, com, np.diag([i_com, i_com, i_com])), "  </link>\n",
        # A revolute joint with wide limits, not "continuous": that would make nq = 2 in Pinocchio.
        '  <joint name="q" type="revolute">\n',
        '    <parent link="base_link"/>\n    <child link="link"/>\n',
        '    <origin xyz="0 0 0" rpy="0 0 0"/>\n    <axis xyz="0 1 0"/>\n',
        f'    <limit lower="-100.0" upper="100.0" effort="{_f(p.effort_max)}" velocity="100.0"/>\n',
        f'    <dynamics damping="{_f(p.viscous)}" friction="0.0"/>\n',
        "  </joint>\n",
        "</robot>\n",
    ])


def main(argv: list[str] | None = None) -> int:
    """Print the URDFs, or (``--write``) regenerate the checked-in copies in ``config/``."""
    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--write", action="store_true", help="write config/rpp.urdf and config/link1dof.urdf")
    args = parser.parse_args(argv)
    rpp = rpp_urdf(RppParameters.from_yaml())
    link = link1dof_urdf(Link1DofParameters.from_yaml())
    if args.write:
        (config_dir() / "rpp.urdf").write_text(rpp)
        (config_dir() / "link1dof.urdf").write_text(link)
    else:
        print(rpp)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
