# Report experiment 14 (section 5.5, figure 13, 14): compliance control, tau = g(q) + J_A^T (K_P x~ - K_D J_A qdot),
# pushing towards x_d = FK(0.1, -0.1, 0.1) behind the wall x0 = 0.6 of stiffness K = 200 N/m. At rest
# K_P (x_d - x) = h_e: along the normal x = (K_P x_d + K x_w) / (K_P + K) (x = 0.609351, f = 1.870 N; the contact force oscillates before it settles); free axes at x_d.
# Gains of the original files: K_P = (50, 80, 100), K_D = (2, 10, 30).
name: exp14_compliance_stiff_wall
description: Compliance control against a wall of K = 200 N/m at x0 = 0.6
duration: 8.0
rpp_sim:
  ros__parameters:
    dt: 0.001
    wall.enabled: true
    wall.axis: x
    wall.position: 0.6
    wall.side: above
    wall.stiffness: 200.0
rpp_controller:
  ros__parameters:
    controller: compliance
    compliance.kp: [50.0, 80.0, 100.0]
    compliance.kd: [2.0, 10.0, 30.0]
    reference.type: step
    reference.space: operational
    reference.points_space: joint        # x_d = FK(0.1, -0.1, 0.1) = (0.64675, 0.06489, 0.36)
    reference.q_final: [0.1, -0.1, 0.1]
