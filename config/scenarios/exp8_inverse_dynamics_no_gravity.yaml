# Report experiment 8 (section 5.2.2, figure 8): experiment 6 without gravity in n(q, qdot):
# joints 1 and 3 are affected, joint 2 (never loaded by gravity) is not.
# (Experiment 6: joint-space inverse dynamics tracking a quintic
# through waypoints at t = (0, 3, 5) s.)
name: exp8_inverse_dynamics_no_gravity
description: Inverse dynamics without the gravity term in n(q, qdot)
duration: 5.0
rpp_sim:
  ros__parameters:
    dt: 0.001
rpp_controller:
  ros__parameters:
    controller: inverse_dynamics
    inverse_dynamics.use_gravity: false
    inverse_dynamics.kp: [600.0, 380.0, 250.0]
    inverse_dynamics.kd: [200.0, 40.0, 15.0]
    reference.type: quintic
    reference.times: [0.0, 3.0, 5.0]
    # one row (theta1, d2, d3) per time
    reference.waypoints: [0.0, 0.0, 0.0,
                          0.3, -0.1, 0.1,
                          0.1, -0.05, 0.0]
