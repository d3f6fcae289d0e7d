# Report experiment 15 (section 5.6, figures 15, 16): impedance control, u = B y + n + J_A^T h_e with
# y = J_A^-1 M_d^-1 (M_d xdd_d + K_D xd~ + K_P x~ - M_d Jdot_A qdot - h_e), so that
# M_d xdd~ + K_D xd~ + K_P x~ = h_e; against the wall x0 = 0.6 of K = 5 N/m. At rest K_P (x_d - x) = h_e
# (x = 0.645986, f = 0.2299 N).
name: exp15a_impedance_soft_wall
description: Impedance control against a wall of K = 5 N/m at x0 = 0.6
duration: 4.0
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
    controller: impedance
    impedance.md: [1.0, 0.1, 1.0]
    impedance.kp: [300.0, 1000.0, 300.0]
    impedance.kd: [30.0, 30.0, 14.0]
    reference.type: step
    reference.space: operational
    reference.points_space: joint        # x_d = FK(0.1, -0.1, 0.1) = (0.64675, 0.06489, 0.36)
    reference.q_final: [0.1, -0.1, 0.1]
