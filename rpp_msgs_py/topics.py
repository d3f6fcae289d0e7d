"""Topic names and QoS of the rpp graph: the one place that knows them.

State and commands are reliable with a deep history, so that a recorder (a third
reader) can fall behind briefly at 1 kHz without a sample being dropped; the robot
description is latched (transient local), as robot_state_publisher does.
"""

from __future__ import annotations

from typing import Any, Callable

from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

JOINT_STATES = "/joint_states"
EFFORT_COMMAND = "/rpp/effort_command"
CONTACT_WRENCH = "/rpp/contact_wrench"
EE_POSE = "/rpp/ee_pose"
CLOCK = "/clock"
ROBOT_DESCRIPTION = "/robot_description"
REFERENCE_COMMAND = "/rpp/reference_command"          # input: joint references from a user node
CARTESIAN_REFERENCE_COMMAND = "/rpp/cartesian_reference_command"   # input: frame-0 references from a user node
CONTROLLER_REFERENCE = "/rpp/controller/reference"    # output: the reference the law tracks
CONTROLLER_ERROR = "/rpp/controller/error"            # output: the law's tracking error
ADMITTANCE_REFERENCE_COMMAND = "/rpp/admittance/reference_command"  # input: the outer loop's nominal x_d
ADMITTANCE_STATE = "/rpp/admittance/state"            # output: the outer loop's z = x_d - x_t, zdot
CONTROLLER_STATE = "/rpp/controller/state"            # output: a law's own state (pi_hat, x_F, ...)
SIM_STATUS = "/rpp/sim/status"
DIAGNOSTICS = "/diagnostics"                          # diagnostic_msgs/DiagnosticArray, the ROS convention
PARAMETER_EVENTS = "/parameter_events"
ROSOUT = "/rosout"

#: Frame of every operational-space quantity (DH frame 0 of the report), and the names of its
#: axes where a JointState carries a frame-0 vector (the controller's Cartesian reference and error).
FRAME0 = "frame0"
FRAME0_AXES = ("x", "y", "z")

STREAM_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                        reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
#: The contact wrench: a stream whose writer keeps its history for readers that join late,
#: so that a controller switching to a law that reads h_e gets the wrench of the state it is
#: answering (published before its subscription existed) and the switch stays bumpless.
WRENCH_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                        reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def stream_publisher(node: Any, msg_type: type, topic: str, qos: QoSProfile = STREAM_QOS) -> Any:
    """A publisher of a 1 kHz stream (STREAM_QOS) without QoS event handlers: rclpy's
    defaults (warnings on incompatible QoS) add a wait-set entry each, paid on every
    executor turn; the streams' QoS is fixed here, so there is nothing to warn about."""
    return node.create_publisher(msg_type, topic, qos,
                                 event_callbacks=PublisherEventCallbacks(use_default_callbacks=False))


def stream_subscription(node: Any, msg_type: type, topic: str, callback: Callable[[Any], None],
                        raw: bool = False, qos: QoSProfile = STREAM_QOS) -> Any:
    """A subscription to a 1 kHz stream; see :func:`stream_publisher`. ``raw``: the
    callback gets the CDR bytes (see :mod:`rpp_msgs_py.cdr`)."""
    return node.create_subscription(msg_type, topic, callback, qos, raw=raw,
                                    event_callbacks=SubscriptionEventCallbacks(use_default_callbacks=False))


class SimTimeThrottle:
    """Lets through one message per period of sim time: the first stamped in each
    period [k / rate, (k + 1) / rate). ``rate_hz = 0`` lets every message through.
    Buckets follow the stamp, so a reset (time going back) publishes again at once.
    Used for the topics that a 1 kHz loop does not need at 1 kHz (pose, clock, the
    controller's reference and error): every message costs each of its readers."""

    def __init__(self, rate_hz: float = 0.0) -> None:
        if not (rate_hz >= 0.0 and rate_hz < float("inf")):
            raise ValueError(f"publish rate must be >= 0 Hz and finite, got {rate_hz!r}")
        self.rate_hz = float(rate_hz)
        self._period_ns = int(round(1e9 / rate_hz)) if rate_hz > 0 else 0
        self._last_bucket: int | None = None

    def due(self, stamp_ns: int) -> bool:
        """Whether the message stamped stamp_ns goes out (and, if so, its period is used)."""
        if not self._period_ns:
            return True
        bucket = stamp_ns // self._period_ns
        if bucket == self._last_bucket:
            return False
        self._last_bucket = bucket
        return True
