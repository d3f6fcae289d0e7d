# Report experiment 12 (section 5.10, figures 24-26), reference 3 of 3: a sinusoid of 1 rad at 2 Hz.
# Same link, gains and initial estimate as exp12a. Tracking converges; the estimate does not: along a
# single sinusoid qdd_r and sin q are nearly proportional, so I and G are not told apart (no
# persistent excitation), which is the report's point about the need for a rich reference.
# The sinusoid starts at q_d = 0 with qdot_d = 12.6 rad/s, from rest: the first 0.5 s are a hard
# transient (torques of some 300-500 N m, I_hat overshooting and briefly negative) before tracking.
name: exp12c_adaptive_link_sinusoid
description: Adaptive control of the 1-DoF link, sinusoid of 1 rad at 2 Hz
duration: 6.0
rpp_sim:
  ros__parameters:
    robot: link1dof
    dt: 0.001
    torque_limit: [0.0]   # the report's experiment runs unsaturated
rpp_controller:
  ros__parameters:
    robot: link1dof
    controller: adaptive
    adaptive.kd: [1.2]
    adaptive.lambda: [40.0]
    adaptive.gamma: [0.05, 0.2, 10.0]
    adaptive.pi_initial: [0.0, 0.0, 0.0]
    adaptive.friction: true
    reference.type: sinusoid
    reference.amplitude: [1.0]
    reference.omega: [12.566370614359172]   # 2 Hz, as the report's files
