# Report experiment 1 (section 5.1, figure 1): joint-space PD with gravity compensation, a step.
name: exp1_joint_pd_step
description: Joint-space PD + gravity compensation g(q), step to q_d = (0.3, -0.1, 0.1)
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
    joint_pd.gravity_compensation: measured
    reference.type: step
    reference.q_final: [0.3, -0.1, 0.1]
