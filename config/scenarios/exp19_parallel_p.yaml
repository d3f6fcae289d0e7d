# Report experiment 19 (section 5.9, figure 21): parallel force/position control,
# x_F = K_F (f_d - f_e) added to the position error of an inner loop
# tracking x_d = FK(0.1, -0.1, 0.1): along the constrained x the force wins, along y and z the position.
# Wall x0 = 0.6, K = 5 N/m, f_d = 0.1 N along x. At rest x = x_d + x_F; P: x = (x_d + K_F f_d + K_F K x_w) / (1 + K_F K) = 0.621274, f = 0.1064 N.
name: exp19_parallel_p
description: Parallel force/position control (P), f_d = 0.1 N, K = 5 N/m
duration: 8.0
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
    parallel.ki: [0.0, 0.0, 0.0]
    reference.type: step
    reference.space: operational
    reference.points_space: joint        # x_d = FK(0.1, -0.1, 0.1) = (0.64675, 0.06489, 0.36)
    reference.q_final: [0.1, -0.1, 0.1]
