# Report experiment 18 (section 5.8, figure 20): force control with an inner position loop,
# x_F = x_r + K_F (f_d - f_e) + K_I integral (f_d - f_e) tracked by the impedance-like inner loop
# M_d xdd + K_D xd + K_P x = K_P x_F. Departure from the report: x_r is the end-effector position when the
# law is switched in (here the start, FK(0) = (0.55, 0, 0.46)), not the origin of frame 0, which would pull
# the free axes out of the workspace. Wall x0 = 0.6, K = 2 N/m, f_d = 0.07 N along x.
# At rest PI: f = f_d = 0.07 N exactly, x = x_w + f_d / K = 0.635.
name: exp18_force_pi
description: Force control with inner position loop (PI), f_d = 0.07 N, K = 2 N/m
duration: 10.0
rpp_sim:
  ros__parameters:
    dt: 0.0005                           # the report's inner gains (M_d = 0.1, K_D = 200 along x) need it: at 1 ms h K_D / M_d = 2, unstable
    torque_limit: [0.0, 0.0, 0.0]   # the report's experiment runs unsaturated
    wall.enabled: true
    wall.axis: x
    wall.position: 0.6
    wall.side: above
    wall.stiffness: 2.0
rpp_controller:
  ros__parameters:
    controller: force
    force.md: [0.1, 0.1, 1.0]
    force.kp: [800.0, 800.0, 500.0]
    force.kd: [200.0, 100.0, 50.0]
    force.f_d: [0.07, 0.0, 0.0]
    force.kf: [10.0, 0.0, 0.0]
    force.ki: [15.0, 0.0, 0.0]
