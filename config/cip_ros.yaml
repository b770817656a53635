# cip_ros parameters: the paper's rig (Section IV) and tuning (Table I).
# A ROS 2 parameters file: `--ros-args --params-file config/cip_ros.yaml` for the
# nodes, and the default configuration of the offline runner. Each node reads only
# the parameters it declares. Units are in the names; see README "Parameters".
/**:
  ros__parameters:
    sample_rate_hz: 1000.0

    # Controller (Table I). Q = 0.01 diag(1 0.1 5 0.2 10) for [x, x_dot, theta, theta_dot, int x].
    controller_type: smc          # ilqr | smc
    q_diag: [0.01, 0.001, 0.05, 0.002, 0.1]
    r: 1.0
    k_sw: 1.0
    alpha: 0.7

    # The controller's and estimator's model of the rig.
    model:
      gravity_m_s2: 9.81
      cart_mass_kg: 0.8
      pendulum_mass_kg: 0.188
      half_length_m: 0.34
      inertia_kg_m2: 0.0072442667   # uniform rod, m_p L^2 / 3 (not in the paper)
      damping_n_m_s: 0.001          # pivot damping k_d (not in the paper)

    # The simulated rig. Equal to the model by default; change it to study model
    # mismatch (for example nuts on the pendulum tip, see config/nuts_on_tip.yaml).
    plant:
      gravity_m_s2: 9.81
      cart_mass_kg: 0.8
      pendulum_mass_kg: 0.188
      half_length_m: 0.34
      inertia_kg_m2: 0.0072442667
      damping_n_m_s: 0.001

    encoder:
      cart_counts_per_m: 80000.0      # RLC2HD
      pendulum_counts_per_rev: 1024.0 # RMB28AC

    stepper:
      microsteps_per_m: 80000.0       # 200 steps x 16 microsteps per 40 mm of belt
      max_velocity_m_s: 1.0
      max_acceleration_m_s2: 20.0

    estimator:
      estimator_type: kalman          # kalman | difference
      cart_accel_noise_m_s2: 0.02         # the stepper imposes the acceleration
      pendulum_accel_noise_rad_s2: 0.1    # ~10 % of the terms near balance
      difference_cutoff_hz: 30.0
