# Report experiment 12 (section 5.10, figures 24-26): Slotine-Li adaptive control of the 1-DoF link
# I qdd + F qd + G sin q = tau (I = 0.1, F = 0.2, G = 1.962), K_D = 1.2, Lambda = 40, from a zero
# initial estimate. The report gives no Gamma; this one (per parameter I, F, G) adapts within the run.
# Reference 1 of 3: a cubic through (0, 2, 1, 5, 0) rad at t = 0..4 s, rich enough to excite every
# column of the regressor: pi_hat converges to (0.1, 0.2, 1.962).
name: exp12a_adaptive_link_cubic
description: Adaptive control of the 1-DoF link, cubic through (0, 2, 1, 5, 0)
duration: 6.0
rpp_sim:
  ros__parameters:
    robot: link1dof
    dt: 0.001
rpp_controller:
  ros__parameters:
    robot: link1dof
    controller: adaptive
    adaptive.kd: [1.2]
    adaptive.lambda: [40.0]
    adaptive.gamma: [0.05, 0.2, 10.0]
    adaptive.pi_initial: [0.0, 0.0, 0.0]
    adaptive.friction: true
    reference.type: cubic
    reference.times: [0.0, 1.0, 2.0, 3.0, 4.0]
    reference.waypoints: [0.0, 2.0, 1.0, 5.0, 0.0]
