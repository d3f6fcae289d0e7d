# Report experiment 4 (section 5.1.3, figure 4): the PD + gravity compensation g(q) of experiment 1
# on a tracking task, a sinusoid of amplitude 0.1 (rad, m) at 1 rad/s on every joint (the
# original files' frequency) around an offset that keeps d2 in [-0.4, 0] and d3 in [-0.15, 0.15].
# The PD is Theorem 1's regulation law, D term -K_d qdot (joint_pd.damping: velocity): it has no
# model of the motion, so it never catches up: after the transient the error stays a sinusoid at
# 1 rad/s and q lags q_d, per joint q / q_d = K_p / (B_ii s^2 + K_d s + K_p) (on d2, B_22 = m2 + m3
# is constant: about 10 % of the amplitude and 0.1 rad of phase). With damping: velocity_error
# (the default) the lag is much smaller (0.3 % on d2). The arm starts at the offset.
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
    joint_pd.damping: velocity
    reference.type: sinusoid
    reference.offset: [0.2, -0.2, 0.0]
    reference.amplitude: [0.1, 0.1, 0.1]
    reference.omega: [1.0, 1.0, 1.0]
