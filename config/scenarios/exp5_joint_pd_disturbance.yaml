# Report experiment 5 (section 5.1.4, figure 5): the PD + gravity compensation g(q) of experiment 1
# (the same step to q_d = (0.3, -0.1, 0.1)) with a sinusoidal input disturbance, 0.01 sin(30 t)
# (N m, N) added by the simulator to every joint's commanded torque. The feedback counteracts it
# but cannot cancel it: once settled, each joint keeps a 30 rad/s oscillation of amplitude about
# 0.01 / |B_ii s^2 + K_d s + K_p| at s = 30j (d2: 7.3e-6 m). Compare with exp1_joint_pd_step.
name: exp5_joint_pd_disturbance
description: Joint-space PD + gravity compensation g(q), step, with a 0.01 sin(30 t) input torque disturbance
duration: 4.0
rpp_sim:
  ros__parameters:
    dt: 0.001
    torque_limit: [0.0, 0.0, 0.0]   # the report's experiment runs unsaturated
    q0: [0.0, 0.0, 0.0]
    disturbance.kind: sinusoid
    disturbance.amplitude: [0.01, 0.01, 0.01]
    disturbance.omega: 30.0
rpp_controller:
  ros__parameters:
    controller: joint_pd
    joint_pd.kp: [400.0, 380.0, 250.0]
    joint_pd.kd: [30.0, 40.0, 15.0]
    joint_pd.gravity_compensation: measured
    reference.type: step
    reference.q_final: [0.3, -0.1, 0.1]
