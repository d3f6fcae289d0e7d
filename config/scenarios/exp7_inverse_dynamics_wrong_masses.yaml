# Report experiment 7 (section 5.2.1, figure 7): experiment 6 with a wrong model in the controller,
# which believes m1 and m3 are twice their true values: joint 3 is clearly affected.
# (Experiment 6: joint-space inverse dynamics tracking a quintic
# through waypoints at t = (0, 3, 5) s.)
name: exp7_inverse_dynamics_wrong_masses
description: Inverse dynamics with the controller believing m1 and m3 doubled
duration: 5.0
rpp_sim:
  ros__parameters:
    dt: 0.001
rpp_controller:
  ros__parameters:
    controller: inverse_dynamics
    model_mass_scale: [2.0, 1.0, 2.0]
    inverse_dynamics.kp: [600.0, 380.0, 250.0]
    inverse_dynamics.kd: [200.0, 40.0, 15.0]
    reference.type: quintic
    reference.times: [0.0, 3.0, 5.0]
    # one row (theta1, d2, d3) per time
    reference.waypoints: [0.0, 0.0, 0.0,
                          0.3, -0.1, 0.1,
                          0.1, -0.05, 0.0]
