# Report experiment 6 (section 5.2, figure 6): joint-space inverse dynamics tracking a quintic
# through waypoints at t = (0, 3, 5) s with zero velocity and acceleration at each waypoint.
name: exp6_inverse_dynamics_quintic
description: Joint-space inverse dynamics, quintic trajectory through (0, 3, 5) s
duration: 5.0
rpp_sim:
  ros__parameters:
    dt: 0.001
rpp_controller:
  ros__parameters:
    controller: inverse_dynamics
    inverse_dynamics.kp: [600.0, 380.0, 250.0]
    inverse_dynamics.kd: [200.0, 40.0, 15.0]
    reference.type: quintic
    reference.times: [0.0, 3.0, 5.0]
    # one row (theta1, d2, d3) per time
    reference.waypoints: [0.0, 0.0, 0.0,
                          0.3, -0.1, 0.1,
                          0.1, -0.05, 0.0]
