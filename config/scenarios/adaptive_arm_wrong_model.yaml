# Beyond the report: Slotine-Li adaptive control of the whole RPP arm, the regressor from Pinocchio
# (33 parameters: 10 inertial per link and the viscous friction), on experiment 6's trajectory,
# starting from experiment 7's wrong model (the controller believes m1 and m3 doubled). It adapts
# the model online and ends tracking far better than the fixed wrong-model inverse dynamics.
name: adaptive_arm_wrong_model
description: Adaptive control of the arm on experiment 6's quintic, from experiment 7's wrong masses
duration: 5.0
rpp_sim:
  ros__parameters:
    dt: 0.001
rpp_controller:
  ros__parameters:
    controller: adaptive
    model_mass_scale: [2.0, 1.0, 2.0]
    adaptive.kd: [30.0, 40.0, 15.0]
    adaptive.lambda: [20.0, 20.0, 20.0]
    adaptive.gamma: [5.0]
    adaptive.friction: true
    reference.type: quintic
    reference.times: [0.0, 3.0, 5.0]
    # one row (theta1, d2, d3) per time
    reference.waypoints: [0.0, 0.0, 0.0,
                          0.3, -0.1, 0.1,
                          0.1, -0.05, 0.0]
