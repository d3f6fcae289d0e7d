# Report experiment 16 (section 5.7, figures 17, 18): admittance control as two nodes. The outer loop
# rpp_admittance turns the nominal x_d (a cubic in frame 0 through the FK of the joint waypoints theta1
# (0, 0, 0), d2 (0, 0, -0.1), d3 (0, 0.1, 0.1) at t = (0, 2, 4) s) and the contact force into the
# compliant frame x_t (M_t zdd + K_Dt zd + K_Pt z = h_e, z = x_d - x_t); rpp_controller's impedance law
# (high gains) tracks x_t, waiting in lockstep for the frame computed from each state. Wall x0 = 0.6,
# K = 5 N/m. At rest the two stiffnesses act in series, 1/K_eff = 1/K_Pt + 1/K_P:
# x = (K_eff x_d + K x_w) / (K_eff + K) (x = 0.608326, f = 0.04163 N).
name: exp16a_admittance_soft_wall
description: Admittance outer loop over an impedance inner loop, wall of K = 5 N/m
duration: 12.0
rpp_sim:
  ros__parameters:
    dt: 0.001
    wall.enabled: true
    wall.axis: x
    wall.position: 0.6
    wall.side: above
    wall.stiffness: 5.0
rpp_controller:
  ros__parameters:
    controller: impedance
    impedance.md: [0.1, 1.0, 1.0]
    impedance.kp: [1000.0, 400.0, 100.0]
    impedance.kd: [30.0, 20.0, 14.0]
    reference.type: topic
    reference.space: operational
    reference.topic_rate: 1000.0         # the outer loop's rate: every step
rpp_admittance:
  ros__parameters:
    m_t: [1.0, 1.0, 1.0]
    k_dt: [2.0, 1.0, 2.0]
    k_pt: [1.0, 1.0, 1.0]
    rate: 1000.0
    reference.type: cubic
    reference.space: operational
    reference.points_space: joint
    reference.times: [0.0, 2.0, 4.0]
    # one row (theta1, d2, d3) per time, mapped to frame 0 by FK
    reference.waypoints: [0.0, 0.0, 0.0,
                          0.0, 0.0, 0.1,
                          0.0, -0.1, 0.1]
