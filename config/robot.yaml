# The RPP arm of the report (numbers from the experiments; frames of section 2.1).
# Single source of truth: config/rpp.urdf is generated from this file by
#   python -m rpp_sim.description --write
# and a test checks that the checked-in URDF matches it.
# Links are solid aluminium (2700 kg/m^3); m1 was computed with pi = 3.14 in the
# original, hence 1.3565 kg rather than 1.3572 kg: the listed masses are used as is.
l0: 0.40      # m, height of DH frame 0 above base frame b
l1: 0.40      # m, link 1 length (solid cylinder)
r1: 0.02      # m, link 1 radius
l2: 0.46      # m, link 2 length (square prism)
b2: 0.03      # m, link 2 side
l3: 0.15      # m, link 3 length (square prism)
b3: 0.01      # m, link 3 side
m1: 1.3565    # kg
m2: 1.1178    # kg
m3: 0.0405    # kg
g: 9.81       # m/s^2, along -z of frame b
q_min: [-3.14, -0.40, -0.15]   # theta1 [rad], d2 [m], d3 [m]
q_max: [3.14, 0.00, 0.15]
fv: [0.0, 0.0, 0.0]            # viscous friction F_v (N m s/rad, N s/m)
fs: [0.0, 0.0, 0.0]            # static (Coulomb) friction F_s (N m, N)
# Actuator peak efforts (theta1 [N m], d2 [N], d3 [N]), the URDF's <limit effort>; rpp_sim
# saturates to them unless its torque_limit says otherwise. theta1 lifts the arm: gravity
# alone needs 7.24 N m at full reach, so 20 N m leaves ~2.8x for acceleration; d2 (horizontal)
# moves links 2 and 3 (1.16 kg, 20 N: ~17 m/s^2); d3 carries link 3 (40 g, 0.4 N of gravity).
# The report's trajectory-tracking experiments stay below them; its step responses (PD and
# operational-space PD, impedance, force control) peak far above for a few ms and are run
# unsaturated by their scenarios, as in the report.
effort_max: [20.0, 20.0, 10.0]
