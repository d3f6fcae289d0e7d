# The 1-DoF link under gravity of the report's adaptive-control experiment (section 5.10):
#   I qdd + F qd + m g d sin(q) = tau, with I = 0.1, F = 0.2, m g d = 1 x 9.81 x 0.2.
inertia: 0.1      # kg m^2, about the joint axis
viscous: 0.2      # N m s/rad
mass: 1.0         # kg
com_distance: 0.2 # m, d: joint axis to centre of mass
g: 9.81           # m/s^2
effort_max: 10.0  # N m, the actuator's peak torque (URDF <limit effort>): 5x the gravity torque m g d
