# Report experiment 6b (section 5.2, text after figure 6): experiment 6 with an identical torque
# saturation on every joint, |tau| <= 7.25 (N m, N): overshoot and a longer settling. Joint 1
# carries gravity (g_1 = 7.2 N m at the final waypoint, 7.24 at theta1 = 0) and experiment 6
# commands up to 7.29 N m on it, so the limit bites there and only there (d2 and d3 need < 0.12 N).
# While saturated theta1 falls behind the quintic and the law, which knows nothing of the limit,
# asks for ever more (up to about 40 N m); the motion stored meanwhile comes out as an overshoot
# past the last waypoint and a settling well after t = 5 s (run to 7 s). No anti-windup: the
# integrator is in the plant, not in the law.
# (Experiment 6: joint-space inverse dynamics tracking a quintic through waypoints at t = (0, 3, 5) s.)
name: exp6b_inverse_dynamics_saturation
description: Inverse dynamics on the quintic of experiment 6, torque saturated at 7.25 on every joint
duration: 7.0
rpp_sim:
  ros__parameters:
    dt: 0.001
    torque_limit: [7.25, 7.25, 7.25]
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
