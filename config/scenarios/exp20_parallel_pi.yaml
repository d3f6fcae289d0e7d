# Report experiment 20 (section 5.9, figure 22, 23): parallel force/position control,
# x_F = K_F (f_d - f_e) + K_I integral (f_d - f_e) added to the position error of an inner loop
# tracking x_d = FK(0.1, -0.1, 0.1): along the constrained x the force wins, along y and z the position.
# Wall x0 = 0.6, K = 5 N/m, f_d = 0.1 N along x. At rest x = x_d + x_F; PI: f = f_d = 0.1 N, x = x_w + f_d / K = 0.62; y, z at x_d (0.06489, 0.36).
name: exp20_parallel_pi
description: Parallel force/position control (PI), f_d = 0.1 N, K = 5 N/m
duration: 12.0
rpp_sim:
  ros__parameters:
    dt: 0.001
    torque_limit: [0.0, 0.0, 0.0]   # the report's experiment runs unsaturated
    wall.enabled: true
    wall.axis: x
    wall.position: 0.6
    wall.side: above
    wall.stiffness: 5.0
rpp_controller:
  ros__parameters:
    controller: parallel
    parallel.md: [0.1, 1.0, 1.0]
    parallel.kp: [200.0, 800.0, 500.0]
    parallel.kd: [80.0, 120.0, 50.0]
    parallel.f_d: [0.1, 0.0, 0.0]
    parallel.kf: [4.0, 0.0, 0.0]
    parallel.ki: [2.0, 0.0, 0.0]
    reference.type: step
    reference.space: operational
    reference.points_space: joint        # x_d = FK(0.1, -0.1, 0.1) = (0.64675, 0.06489, 0.36)
    reference.q_final: [0.1, -0.1, 0.1]
