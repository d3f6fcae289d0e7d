# Report experiment 10 (section 5.3.1, figure 10): experiment 9 without gravity compensation.
# At rest J_A^T K_P (x_d - x) = g(q): an offset along the axes gravity loads (y of frame 0 is up).
name: exp10_operational_pd_no_gravity
description: Operational-space PD without gravity compensation (offset where J_A^T K_P x~ = g(q))
duration: 4.0
rpp_sim:
  ros__parameters:
    dt: 0.001
    torque_limit: [0.0, 0.0, 0.0]   # the report's experiment runs unsaturated
rpp_controller:
  ros__parameters:
    controller: operational_pd
    operational_pd.kp: [700.0, 700.0, 700.0]
    operational_pd.kd: [50.0, 50.0, 50.0]
    operational_pd.gravity_compensation: none
    reference.type: step
    reference.space: operational
    reference.points_space: joint        # x_d given as the joint values it is the FK of
    reference.q_final: [0.1, -0.1, 0.0]
