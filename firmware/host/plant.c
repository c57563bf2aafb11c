/* The plant model of the host build (see plant.h). */
#include "plant.h"

#include <math.h>

#define MAGNET_CONTACT_V 1e-6
#define MAX_STEP_S 0.0005

void plant_init(plant_t *p, double k_scale, double initial_y_v, double initial_u_v)
{
    p->m_kg = 2.12e-2;
    p->g = 9.8;
    p->y0_v = -7.47;
    p->gamma_v_per_m = 328.0;
    p->i0_a = 0.514;
    p->rho_i_a_per_v = 0.166;
    p->k = 1.2e-4 * k_scale;
    p->floor_y_v = 2.5;
    p->y_v = initial_y_v;
    p->v_v_per_s = 0.0;
    p->u_v = initial_u_v;
    p->on_floor = 0;
    p->stuck = 0;
}

double plant_equilibrium_u(const plant_t *p, double y_v, double k_scale)
{
    double k = p->k / k_scale;
    return ((y_v - p->y0_v) / p->gamma_v_per_m * sqrt(p->m_kg * p->g / k) - p->i0_a)
        / p->rho_i_a_per_v;
}

static double accel(const plant_t *p, double y, double i2)
{
    double d = y - p->y0_v, gm = p->gamma_v_per_m;
    return gm * p->g - p->k * i2 * gm * gm * gm / (p->m_kg * d * d);
}

void plant_advance(plant_t *p, double dt_s)
{
    int n, j;
    double h, i, i2, y, v, k1y, k1v, k2y, k2v, k3y, k3v, k4y, k4v;
    if (dt_s <= 0.0 || p->stuck) {
        return;
    }
    n = (int)ceil(dt_s / MAX_STEP_S - 1e-9);
    if (n < 1) {
        n = 1;
    }
    h = dt_s / n;
    i = p->rho_i_a_per_v * p->u_v + p->i0_a;
    i2 = i > 0.0 ? i * i : 0.0;
    y = p->y_v;
    v = p->v_v_per_s;
    for (j = 0; j < n; j++) {
        if (p->on_floor) {
            if (accel(p, p->floor_y_v, i2) >= 0.0) {
                continue; /* gravity wins: the sphere stays on its support */
            }
            p->on_floor = 0;
        }
        k1y = v;
        k1v = accel(p, y, i2);
        k2y = v + 0.5 * h * k1v;
        k2v = accel(p, y + 0.5 * h * k1y, i2);
        k3y = v + 0.5 * h * k2v;
        k3v = accel(p, y + 0.5 * h * k2y, i2);
        k4y = v + h * k3v;
        k4v = accel(p, y + h * k3y, i2);
        y += h / 6.0 * (k1y + 2.0 * k2y + 2.0 * k3y + k4y);
        v += h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v);
        if (!(y - p->y0_v > MAGNET_CONTACT_V)) { /* also NaN */
            y = p->y0_v;
            v = 0.0;
            p->stuck = 1;
            break;
        }
        if (y >= p->floor_y_v) {
            y = p->floor_y_v;
            v = 0.0;
            p->on_floor = 1;
        }
    }
    p->y_v = y;
    p->v_v_per_s = v;
}
