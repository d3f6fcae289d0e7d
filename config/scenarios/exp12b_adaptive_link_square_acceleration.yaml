# Report experiment 12 (section 5.10, figures 24-26), reference 2 of 3: a square wave on the
# acceleration, period 2 s (amplitude 4 rad/s^2, so q_d swings smoothly between 0 and 1 rad).
# Same link, gains and initial estimate as exp12a. The tracking error vanishes; the estimate moves
# towards pi but a single periodic swing excites its columns less than the cubic does.
name: exp12b_adaptive_link_square_acceleration
description: Adaptive control of the 1-DoF link, square wave on the acceleration (period 2 s)
duration: 6.0
rpp_sim:
  ros__parameters:
    robot: link1dof
    dt: 0.001
rpp_controller:
  ros__parameters:
    robot: link1dof
    controller: adaptive
    adaptive.kd: [1.2]
    adaptive.lambda: [40.0]
    adaptive.gamma: [0.05, 0.2, 10.0]
    adaptive.pi_initial: [0.0, 0.0, 0.0]
    adaptive.friction: true
    reference.type: square_acceleration
    reference.amplitude: [4.0]          # rad/s^2: q_d swings between 0 and 1 rad
    reference.omega: [3.141592653589793]   # period 2 s
