"""Topic names and QoS of the rpp graph: the one place that knows them.

State and commands are reliable with a deep history, so that a recorder (a third
reader) can fall behind briefly at 1 kHz without a sample being dropped; the robot
description is latched (transient local), as robot_state_publisher does.
"""

from __future__ import annotations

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
