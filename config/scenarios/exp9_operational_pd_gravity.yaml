# Report experiment 9 (section 5.3, figure 9): operational-space PD with gravity compensation g(q)
# regulating the end effector to x_d = FK(0.1, -0.1, 0) in frame 0 (the report's text says
# d3 = 0.05; its figure and files use 0): x reaches x_d exactly.
name: exp9_operational_pd_gravity
description: Operational-space PD + g(q), step to x_d = FK(0.1, -0.1, 0)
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
    operational_pd.gravity_compensation: measured
    reference.type: step
    reference.space: operational
    reference.points_space: joint        # x_d given as the joint values it is the FK of
    reference.q_final: [0.1, -0.1, 0.0]
