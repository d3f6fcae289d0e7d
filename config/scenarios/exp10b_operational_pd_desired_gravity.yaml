# Report experiment 10b (section 5.3, figure 11 on p. 18): experiment 9 with the gravity compensated
# at the fixed desired pose, g(q_d) with q_d = IK(x_d): a constant x_d is still reached, by another transient.
name: exp10b_operational_pd_desired_gravity
description: Operational-space PD with gravity compensated at the desired pose g(IK(x_d))
duration: 4.0
rpp_sim:
  ros__parameters:
    dt: 0.001
    torque_limit: [0.0, 0.0, 0.0]   # the report's experiment runs unsaturated
rpp_controller:
  ros__parameters:
    controller: operational_pd
    operational_pd.kp: [700.0, 700.0, 700.0]
    operational_pd.kd: [50.0, 50.0, 50.0]
    operational_pd.gravity_compensation: desired
    reference.type: step
    reference.space: operational
    reference.points_space: joint        # x_d given as the joint values it is the FK of
    reference.q_final: [0.1, -0.1, 0.0]
