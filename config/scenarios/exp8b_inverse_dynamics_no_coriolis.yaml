# Report experiment 8b (section 5.2.3, first point): experiment 6 without C(q, qdot) qdot in the
# law. At rest qdot = 0 and C qdot vanishes, so the arm comes to rest at the same point as with it
# (the last waypoint); during the motion the uncompensated Coriolis/centrifugal torques show as a
# larger tracking error (mostly on d3, pushed by the centrifugal term of theta1's rotation).
# Run to 7 s to show the rest point. (Experiment 6: joint-space inverse dynamics tracking a
# quintic through waypoints at t = (0, 3, 5) s.)
name: exp8b_inverse_dynamics_no_coriolis
description: Inverse dynamics on the quintic of experiment 6 without the C(q, qdot) qdot term
duration: 7.0
rpp_sim:
  ros__parameters:
    dt: 0.001
rpp_controller:
  ros__parameters:
    controller: inverse_dynamics
    inverse_dynamics.use_coriolis: false
    inverse_dynamics.kp: [600.0, 380.0, 250.0]
    inverse_dynamics.kd: [200.0, 40.0, 15.0]
    reference.type: quintic
    reference.times: [0.0, 3.0, 5.0]
    # one row (theta1, d2, d3) per time
    reference.waypoints: [0.0, 0.0, 0.0,
                          0.3, -0.1, 0.1,
                          0.1, -0.05, 0.0]
