# Report experiment 8b (section 5.2.3, second point): inverse dynamics without B(q) (y is applied as
# a torque, tau = y + C qdot + g), with the gains of experiment 6, on a step of theta1 (0 -> 0.3 rad)
# together with a step of d3 (0 -> 0.1 m); d2 holds -0.1 m, away from its stop at 0.
# The report expects that "if we apply a step to only one joint ... without B(q) the joints are
# coupled". On this arm they are not, in that sense: B(q) is diagonal (B_11 depends on d3, B_22 and
# B_33 are constant) and the law still cancels C qdot + g, so B qdd = y and a step on theta1 alone
# leaves d2 and d3 exactly at rest, with or without B. What B decouples is the dynamics: without it
# qdd_1 = y_1 / B_11(d3), so theta1's response depends on where d3 is (here by a few microradians:
# m3 is light and B_11 changes by only 1.6 % over d3's 0.1 m), whereas with B every joint follows its
# own fixed q_tilde'' + K_d q_tilde' + K_p q_tilde = 0 whatever the others do. Compare with the same
# run with theta1's step alone (reference.q_final: [0.3, -0.1, 0.0]) and with use_inertia: true.
name: exp8b_inverse_dynamics_no_inertia
description: Inverse dynamics without B(q), steps on theta1 and d3 together
duration: 3.0
rpp_sim:
  ros__parameters:
    dt: 0.001
    torque_limit: [0.0, 0.0, 0.0]   # the report's experiment runs unsaturated
    q0: [0.0, -0.1, 0.0]
rpp_controller:
  ros__parameters:
    controller: inverse_dynamics
    inverse_dynamics.use_inertia: false
    inverse_dynamics.kp: [600.0, 380.0, 250.0]
    inverse_dynamics.kd: [200.0, 40.0, 15.0]
    reference.type: step
    reference.q_final: [0.3, -0.1, 0.1]
