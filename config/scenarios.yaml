# Named experiments of the paper (Section IV). initial_state is
# [x (m), x_dot (m/s), theta (rad), theta_dot (rad/s)]; disturbance segments are
# matched accelerations d_m(t) (m/s^2), eq. (7).
stabilization:
  description: "Tables II-III, Figs. 3-5: balance from x(t0) = [0.036 0 0.124 0]"
  duration_s: 50.0
  initial_state: [0.036, 0.0, 0.124, 0.0]
  disturbance: []
disturbance:
  description: "Figs. 6-8: step d_m = 0.08 on [30, 50) s, then 0.08 sin(0.1 t) on [70, 90) s"
  duration_s: 100.0
  initial_state: [0.036, 0.0, 0.124, 0.0]
  disturbance:
    - {kind: step, start_s: 30.0, end_s: 50.0, amplitude_m_s2: 0.08}
    - {kind: sine, start_s: 70.0, end_s: 90.0, amplitude_m_s2: 0.08,
       angular_frequency_rad_s: 0.1}
