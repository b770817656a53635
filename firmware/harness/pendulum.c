#include "pendulum.h"

#include <math.h>

void pendulum_init_paper(pendulum_t *p, double theta, double rate)
{
    const double m_p = 0.188, l = 0.34, k_d = 0.001, g = 9.81;
    /* Written as cip_ros.core does (m_p * L**2), so that both round alike. */
    const double inertia = m_p * pow(l, 2.0) / 3.0;
    const double j = inertia + m_p * pow(l, 2.0);
    p->gravity_1_s2 = m_p * g * l / j;
    p->input_1_m = m_p * l / j;
    p->damping_1_s = k_d / j;
    p->theta = theta;
    p->rate = rate;
}

void pendulum_kick(pendulum_t *p, double dv_m_s)
{
    p->rate -= p->input_1_m * cos(p->theta) * dv_m_s;
}

static double accel(const pendulum_t *p, double theta, double rate)
{
    return p->gravity_1_s2 * sin(theta) - p->damping_1_s * rate;
}

void pendulum_rk4(pendulum_t *p, double h)
{
    /* The same sequence of operations as cip_ros.core.plant.rk4_pendulum_step (u = 0). */
    double theta = p->theta, rate = p->rate, h2 = 0.5 * h;
    double a1 = accel(p, theta, rate);
    double r2 = rate + h2 * a1;
    double a2 = accel(p, theta + h2 * rate, r2);
    double r3 = rate + h2 * a2;
    double a3 = accel(p, theta + h2 * r2, r3);
    double r4 = rate + h * a3;
    double a4 = accel(p, theta + h * r3, r4);
    double h6 = h / 6.0;
    p->theta = theta + h6 * (rate + 2.0 * r2 + 2.0 * r3 + r4);
    p->rate = rate + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4);
}
