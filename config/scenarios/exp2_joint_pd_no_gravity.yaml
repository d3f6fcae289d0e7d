# Report experiment 2 (section 5.1.1, figure 2): the same PD without gravity compensation:
# a steady-state offset where Kp (q_d - q) = g(q) (theta1 about 0.017 rad, d3 tiny, d2 none).
name: exp2_joint_pd_no_gravity
description: Joint-space PD without gravity compensation, step to q_d = (0.3, -0.1, 0.1)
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
    joint_pd.gravity_compensation: none
    reference.type: step
    reference.q_final: [0.3, -0.1, 0.1]
