# Report experiment 11 (section 5.4, figure 11 on p. 19): operational-space inverse dynamics tracking a
# quintic in frame 0 through the FK of joint waypoints at t = (0, 2, 4) s (theta1 (0, 0, 0.1),
# d2 (0, -0.1, 0), d3 (0, 0.1, 0)), zero velocity and acceleration at each waypoint.
name: exp11_operational_inverse_dynamics
description: Operational-space inverse dynamics, Cartesian quintic through FK of joint waypoints
duration: 5.0
rpp_sim:
  ros__parameters:
    dt: 0.001
rpp_controller:
  ros__parameters:
    controller: operational_inverse_dynamics
    operational_inverse_dynamics.kp: [700.0, 900.0, 700.0]
    operational_inverse_dynamics.kd: [50.0, 70.0, 50.0]
    reference.type: quintic
    reference.space: operational
    reference.points_space: joint
    reference.times: [0.0, 2.0, 4.0]
    # one row (theta1, d2, d3) per time, mapped to frame 0 by FK
    reference.waypoints: [0.0, 0.0, 0.0,
                          0.0, -0.1, 0.1,
                          0.1, 0.0, 0.0]
