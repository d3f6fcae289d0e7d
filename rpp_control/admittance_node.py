"""``rpp_admittance``: the admittance outer loop (report 5.7) as a node of its own.

It reads the contact wrench h_e (``/rpp/contact_wrench``) and its nominal reference x_d
(its own ``reference.*`` generator, the same Cartesian references as the controller, or
``/rpp/admittance/reference_command`` with ``reference.type: topic``), integrates the
compliant frame M_t zdd + K_Dt zd + K_Pt z = h_e with z = x_d - x_t
(:mod:`rpp_control.admittance`), and publishes x_t, xdot_t, xdd_t on
``/rpp/cartesian_reference_command`` (trajectory_msgs/MultiDOFJointTrajectory, frame0),
stamped with the state whose wrench it answers. ``rpp_controller`` runs the inner motion
loop on it (``reference.type: topic``, ``reference.space: operational``, an impedance law
with high gains), and, with ``reference.topic_rate`` equal to this node's ``rate``, answers
each state only with the compliant frame computed from that state: a lockstep run with
both nodes stays bit-reproducible. In real time it answers each state at once with the latest
frame and holds the last one if this node dies (its ``reference.topic_sync``). ``rate`` (Hz
of sim time, read-only; 0: every step) lets the outer loop run slower than the inner one, the
report's point. Its own state (z, zdot) goes out on ``/rpp/admittance/state`` so bags show it.

Gains ``m_t``, ``k_dt``, ``k_pt`` (per frame-0 axis; ``damping: ratio`` sets
K_Dt = 2 zeta_t sqrt(M_t K_Pt)) and the reference are live parameters, validated like
the controller's: a rejected change says why and keeps the old values.
"""

from __future__ import annotations

import sys

if __name__ == "__main__":          # before the imports below (seconds on a loaded machine)
    from rpp_msgs_py.stopping import catch_early_signals
    catch_early_signals()

import time
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
from geometry_msgs.msg import WrenchStamped
from rclpy.node import Node
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import MultiDOFJointTrajectory

from rpp_msgs_py import batching, cdr, convert, topics
from rpp_msgs_py.executor import busy_wait_spec
from rpp_msgs_py.params import ParameterTable, ParamSpec, float_spec, floats_spec
from rpp_msgs_py.stopping import run_node
from rpp_sim.model import RppModel, load_model
from rpp_sim.realtime import parse_cpus, placement_specs

from .admittance import AdmittanceGains, AdmittanceState, admittance_step, compliant_frame
from .controller_node import placed_executor, reference_generator, reference_specs
from .trajectory import CartesianReference, ReferenceGenerator, in_space

NODE_NAME = "rpp_admittance"
DEFAULTS = AdmittanceGains()
#: Wall seconds after which the first compliant frame goes out once more when no second wrench
#: has come (see :meth:`AdmittanceNode._resend_first_frame`).
RESEND_FIRST_FRAME_S = 1.0


def parameter_specs() -> list[ParamSpec]:
    """The outer loop's parameters (ros__parameters of node ``rpp_admittance``)."""
    zeta = tuple(float(d / (2.0 * np.sqrt(m * k))) for d, m, k in zip(DEFAULTS.k_dt, DEFAULTS.m_t, DEFAULTS.k_pt))
    return [
        ParamSpec("robot_parameters_file", "str", "", "the arm's YAML (empty: config/robot.yaml): its kinematics map "
                  "joint-space references to frame 0", read_only=True),
        floats_spec("m_t", DEFAULTS.m_t, "M_t, apparent mass of the compliant frame per frame-0 axis, kg",
                    minimum=1e-9),
        floats_spec("k_dt", DEFAULTS.k_dt, "K_Dt, damping of the compliant frame, N s/m (damping: gains)",
                    minimum=0.0),
        floats_spec("k_pt", DEFAULTS.k_pt, "K_Pt, stiffness of the compliant frame, N/m", minimum=0.0),
        ParamSpec("damping", "str", "gains", "gains: k_dt as given; ratio: k_dt = 2 zeta_t sqrt(m_t k_pt)",
                  choices=("gains", "ratio")),
        floats_spec("zeta_t", zeta, "damping ratio of the compliant frame (damping: ratio)", minimum=0.0),
        float_spec("rate", 0.0, f"outer-loop rate, Hz of sim time (0: every {topics.CONTACT_WRENCH}, i.e. every "
                   "step); rpp_controller's reference.topic_rate must be the same", read_only=True, minimum=0.0,
                   maximum=1e6),
        float_spec("state_publish_rate", 100.0, f"messages per second of sim time on {topics.ADMITTANCE_STATE} "
                   "(0: one per update)", minimum=0.0, maximum=1e6),
        busy_wait_spec("the next contact wrench"),
        *placement_specs("admittance outer loop", "at start-up"),
        *reference_specs(),
    ]


@dataclass(frozen=True)
class AdmittanceConfig:
    """Validated outer-loop settings: the compliant frame's gains and the nominal reference."""

    gains: AdmittanceGains
    reference: ReferenceGenerator | None        # None: follow /rpp/admittance/reference_command


def admittance_config(values: Mapping[str, Any], model: RppModel) -> AdmittanceConfig:
    """Build (and so validate) the configuration the parameter values describe."""
    parse_cpus(values["realtime.cpus"])
    gains = AdmittanceGains.from_values(values["m_t"], values["k_dt"], values["k_pt"],
                                        zeta_t=values["zeta_t"] if values["damping"] == "ratio" else None)
    return AdmittanceConfig(gains, reference_generator(values, model))


class AdmittanceNode(Node):
    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self.model: RppModel | None = None
        self.params = ParameterTable(self, parameter_specs(), self._build, self._on_change)
        self.state: AdmittanceState | None = None            # None until the first wrench (then z = 0)
        self._nominal: CartesianReference | None = None      # reference.type topic: the latest x_d
        self._rate_throttle = topics.SimTimeThrottle(self.params.values["rate"])
        self._state_throttle = topics.SimTimeThrottle(self.params.values["state_publish_rate"])
        self.updates = 0
        # The streams go in batches to the recorder too (rpp_msgs_py.batching): it reads neither itself.
        self.frame_pub = batching.BatchedPublisher(self, MultiDOFJointTrajectory, topics.CARTESIAN_REFERENCE_COMMAND)
        self.state_pub = batching.BatchedPublisher(self, JointState, topics.ADMITTANCE_STATE)
        self._state_codec = cdr.JointStateCodec(topics.FRAME0_AXES, topics.FRAME0)
        # WRENCH_QOS, as the controller: matched a little late, this reader still gets the wrench of state 0
        topics.stream_subscription(self, WrenchStamped, topics.CONTACT_WRENCH, self._on_wrench, qos=topics.WRENCH_QOS)
        self._first_frame: tuple[Any, float] | None = None    # (the first frame, when it went out), until resent
        self.create_timer(0.25, self._resend_first_frame)
        topics.stream_subscription(self, MultiDOFJointTrajectory, topics.ADMITTANCE_REFERENCE_COMMAND,
                                   self._on_nominal)

    def _build(self, values: Mapping[str, Any]) -> AdmittanceConfig:
        if self.model is None:
            model = load_model("rpp", values["robot_parameters_file"] or None)
            assert isinstance(model, RppModel)
            self.model = model
        return admittance_config(values, self.model)

    def _on_change(self, config: AdmittanceConfig, changed: set[str]) -> None:
        if "state_publish_rate" in changed:
            self._state_throttle = topics.SimTimeThrottle(self.params.values["state_publish_rate"])

    def _on_nominal(self, msg: MultiDOFJointTrajectory) -> None:
        try:
            self._nominal = CartesianReference(*convert.cartesian_arrays(msg, topics.FRAME0))
        except convert.MessageError as exc:
            self.get_logger().warning(f"dropped nominal reference: {exc}", throttle_duration_sec=1.0)

    def _on_wrench(self, msg: WrenchStamped) -> None:
        """One outer-loop update per period of ``rate``, answering the state of this wrench."""
        stamp = convert.time_ns(msg.header.stamp)
        if not self._rate_throttle.due(stamp):
            return
        t, h_e = stamp * 1e-9, convert.wrench_force(msg)
        if self.state is None or t < self.state.t:        # the first update, or the simulator was reset
            self.state = AdmittanceState(t, np.zeros(3), np.zeros(3))
        cfg = self.params.config
        nominal = cfg.reference.sample(t) if cfg.reference is not None else self._nominal
        if nominal is None:
            self._nominal = nominal = self._hold_nominal()
        x_d = in_space(self.model, nominal, "operational")
        assert isinstance(x_d, CartesianReference)
        self.state = admittance_step(cfg.gains, self.state, t, h_e)
        x_t = compliant_frame(x_d, self.state, cfg.gains, h_e)
        frame = convert.cartesian_reference(t, x_t.x, x_t.xdot, x_t.xddot, topics.FRAME0)
        self.frame_pub.publish(frame)
        self.updates += 1
        self._first_frame = (frame, time.monotonic()) if self.updates == 1 else None
        if self._state_throttle.due(stamp):
            self.state_pub.publish(self._state_codec.encode(stamp, self.state.z, self.state.zdot))

    def destroy_node(self) -> None:
        """The messages still waiting for their batch go to the recorder first."""
        batching.close_node(self)
        super().destroy_node()

    def _resend_first_frame(self) -> None:
        """The first frame once more when no second wrench came within RESEND_FIRST_FRAME_S: in
        lockstep the run waits for it, and a controller whose subscription matched this node's
        publisher just after it went out (a loaded machine starting the processes) would wait
        for ever. The controller keeps frames by stamp, so a repeated one changes nothing."""
        if self._first_frame is not None and time.monotonic() - self._first_frame[1] > RESEND_FIRST_FRAME_S:
            self.frame_pub.publish(self._first_frame[0])
            self._first_frame = None
            self.get_logger().info(f"no second {topics.CONTACT_WRENCH} within {RESEND_FIRST_FRAME_S:g} s of the "
                                   f"first: sent the first frame again on {topics.CARTESIAN_REFERENCE_COMMAND}")

    def _hold_nominal(self) -> CartesianReference:
        """Before the first nominal reference from the topic: hold the home pose (q = 0), with a warning."""
        assert self.model is not None
        home = CartesianReference(self.model.ee_position(np.zeros(3)).copy(), np.zeros(3), np.zeros(3))
        self.get_logger().warning(f"no nominal reference on {topics.ADMITTANCE_REFERENCE_COMMAND} yet: holding "
                                  f"x_d = {np.round(home.x, 6).tolist()} (the home pose)")
        return home


def main(argv: list[str] | None = None) -> int:
    return run_node(argv, AdmittanceNode, placed_executor)


if __name__ == "__main__":
    sys.exit(main(sys.argv))
