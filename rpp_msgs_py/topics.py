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
REFERENCE_COMMAND = "/rpp/reference_command"          # input: references from a user node
CONTROLLER_REFERENCE = "/rpp/controller/reference"    # output: the reference the law tracks
CONTROLLER_ERROR = "/rpp/controller/error"            # output: the law's tracking error
SIM_STATUS = "/rpp/sim/status"
PARAMETER_EVENTS = "/parameter_events"
ROSOUT = "/rosout"

#: Frame of every operational-space quantity (DH frame 0 of the report).
FRAME0 = "frame0"

STREAM_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                        reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)



def stream_publisher(node: Any, msg_type: type, topic: str) -> Any:
    """A publisher of a 1 kHz stream (STREAM_QOS) without QoS event handlers: rclpy's
    defaults (warnings on incompatible QoS) add a wait-set entry each, paid on every
    executor turn; the streams' QoS is fixed here, so there is nothing to warn about."""
    return node.create_publisher(msg_type, topic, STREAM_QOS,
                                 event_callbacks=PublisherEventCallbacks(use_default_callbacks=False))


def stream_subscription(node: Any, msg_type: type, topic: str, callback: Callable[[Any], None]) -> Any:
    """A subscription to a 1 kHz stream; see :func:`stream_publisher`."""
    return node.create_subscription(msg_type, topic, callback, STREAM_QOS,
                                    event_callbacks=SubscriptionEventCallbacks(use_default_callbacks=False))
