# Report experiment 4 (section 5.1.3, figure 4): the PD + gravity compensation g(q) of experiment 1
# on a tracking task, a sinusoid of amplitude 0.1 (rad, m) at 1 rad/s on every joint (the
# original files' frequency) around an offset that keeps d2 in [-0.4, 0] and d3 in [-0.15, 0.15].
# Without a model of the motion (no B qdd_d) the PD never catches up: after the transient the
# error stays a sinusoid at 1 rad/s and q lags q_d. This project's PD damps the velocity error,
# K_d (qdot_d - qdot), so per joint e / q_d = B_ii s^2 / (B_ii s^2 + K_d s + K_p): on d2 (B_22 =
# m2 + m3, constant) about 0.3 % of the amplitude and a 0.3 mrad phase lag at 1 rad/s, much less
# than the report's -K_d qdot (about 10 % and 0.1 rad). The arm starts at the offset.
name: exp4_joint_pd_sinusoid
description: Joint-space PD + gravity compensation g(q) tracking q_d = (0.2, -0.2, 0) + 0.1 sin(t)
duration: 8.0
rpp_sim:
  ros__parameters:
    dt: 0.001
    q0: [0.2, -0.2, 0.0]
rpp_controller:
  ros__parameters:
    controller: joint_pd
    joint_pd.kp: [400.0, 380.0, 250.0]
    joint_pd.kd: [30.0, 40.0, 15.0]
    joint_pd.gravity_compensation: measured
    reference.type: sinusoid
    reference.offset: [0.2, -0.2, 0.0]
    reference.amplitude: [0.1, 0.1, 0.1]
    reference.omega: [1.0, 1.0, 1.0]
