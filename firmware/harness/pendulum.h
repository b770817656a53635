/*
 * The pendulum on the simulated cart (the paper's model, Section II):
 *   J theta'' = m_p g L sin(theta) - m_p L a cos(theta) - k_d theta',  J = I + m_p L^2,
 * theta = 0 upright. The stepper holds a constant rate within a tick, so the cart
 * velocity is piecewise constant: each change dv at a tick boundary is an acceleration
 * impulse, theta' -= (m_p L / J) cos(theta) dv, and between boundaries the pendulum
 * swings with a = 0 (one classical RK4 step per 1 ms tick), as cip_ros.core.plant does.
 * Floating point is fine here: this is the host harness, not firmware.
 */
#ifndef CIP_PENDULUM_H
#define CIP_PENDULUM_H

typedef struct {
    double gravity_1_s2; /* m_p g L / J */
    double input_1_m;    /* m_p L / J */
    double damping_1_s;  /* k_d / J */
    double theta;        /* rad, 0 upright */
    double rate;         /* rad/s */
} pendulum_t;

/* The paper's pendulum: m_p = 0.188 kg, L = 0.34 m, I = m_p L^2 / 3, k_d = 0.001 N m s,
 * g = 9.81 m/s^2. */
void pendulum_init_paper(pendulum_t *p, double theta, double rate);

/* A change dv (m/s) of the cart velocity, at once. */
void pendulum_kick(pendulum_t *p, double dv_m_s);

/* h seconds with the cart at constant velocity. */
void pendulum_rk4(pendulum_t *p, double h);

#endif
