# Report experiment 3 (section 5.1.2, figure 3): gravity compensated at the fixed desired
# configuration, g(q_d), instead of g(q). Compare with exp1_joint_pd_step.
name: exp3_joint_pd_fixed_gravity
description: Joint-space PD + fixed gravity compensation g(q_d), step to q_d = (0.3, -0.1, 0.1)
duration: 4.0
rpp_sim:
  ros__parameters:
    dt: 0.001
    torque_limit: [0.0, 0.0, 0.0]   # the report's experiment runs unsaturated
    q0: [0.0, 0.0, 0.0]
rpp_controller:
  ros__parameters:
    controller: joint_pd
    joint_pd.kp: [400.0, 380.0, 250.0]
    joint_pd.kd: [30.0, 40.0, 15.0]
    joint_pd.gravity_compensation: desired
    reference.type: step
    reference.q_final: [0.3, -0.1, 0.1]
