"""Control laws of the report (section 5), as plain functions of (model, state,
reference, gains, law state). No rclpy, no clock, no logging.

One module per family: :mod:`.joint` (5.1 PD + gravity compensation, 5.2 inverse
dynamics), :mod:`.operational` (5.3, 5.4), :mod:`.interaction` (5.5 compliance, 5.6
impedance, 5.8 force control with inner position loop, 5.9 parallel force/position; the
admittance outer loop of 5.7 is :mod:`rpp_control.admittance`), :mod:`.adaptive` (5.10);
what a law is: :mod:`.base`. :data:`LAWS` is the registry the controller node serves: adding an
architecture means adding a class here, not a node.
"""

from __future__ import annotations

from .adaptive import AdaptiveState, SlotineLiAdaptive
from .base import ControlLaw, GainSpec, LawOutput, OptionSpec, RobotState
from .interaction import ComplianceControl, ForceControl, ForceLoopState, ImpedanceControl, ParallelForcePositionControl
from .joint import JointInverseDynamics, JointPDGravity
from .operational import OperationalInverseDynamics, OperationalPDGravity

LAWS: dict[str, ControlLaw] = {law.name: law for law in (
    JointPDGravity(), JointInverseDynamics(), OperationalPDGravity(), OperationalInverseDynamics(),
    ComplianceControl(), ImpedanceControl(), ForceControl(), ParallelForcePositionControl(), SlotineLiAdaptive())}

__all__ = ["LAWS", "AdaptiveState", "ComplianceControl", "ControlLaw", "ForceControl", "ForceLoopState", "GainSpec",
           "ImpedanceControl", "JointInverseDynamics", "JointPDGravity", "LawOutput", "OperationalInverseDynamics",
           "OperationalPDGravity", "OptionSpec", "ParallelForcePositionControl", "RobotState", "SlotineLiAdaptive"]
