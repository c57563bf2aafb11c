/* The simulated plant (see plant.h). */
#include "plant.h"

#include <math.h>
#include <string.h>

static double sq_pos(double i) { return i > 0.0 ? i * i : 0.0; }

int plant_integrate(plant_t *p, double dt_s, double u0, double rate)
{
    const double n_f = ceil(dt_s / p->max_step_s - 1e-9);
    const double cg = p->cg, ck = p->ck, rho = p->rho, i0 = p->i0, y0 = p->y0;
    const double floor_v = p->floor_v, contact = PLANT_MAGNET_CONTACT_V;
    const int is_const = rate == 0.0;
    long long n, j;
    double h, hh, h6, y = p->y, v = p->v, ia2 = 0.0, im2 = 0.0, ib2 = 0.0;
    int on_floor = p->on_floor, stuck = p->stuck;
    if (!isfinite(n_f) || n_f > 1e15) {
        return -1;
    }
    n = n_f < 1.0 ? 1 : (long long)n_f;
    h = dt_s / (double)n;
    hh = 0.5 * h;
    h6 = h / 6.0;
    p->substeps += n;
    if (is_const) {
        ia2 = im2 = ib2 = sq_pos(rho * u0 + i0); /* the same at every stage */
    }
    for (j = 0; j < (stuck ? 0 : n); j++) {
        double d, k1v, k2v, k3v, k4v, y2, v2, y3, v3, y4, v4;
        if (!is_const) {
            double ua = u0 + rate * ((double)j * h);
            ia2 = sq_pos(rho * ua + i0);
            im2 = sq_pos(rho * (ua + rate * hh) + i0);
            ib2 = sq_pos(rho * (ua + rate * h) + i0);
        }
        if (on_floor) {
            d = floor_v - y0;
            if (cg - ck * ia2 / (d * d) >= 0.0) {
                continue; /* gravity wins: the sphere stays on its support */
            }
            on_floor = 0;
        }
        d = y - y0;
        if (d <= contact) { stuck = 1; break; }
        k1v = cg - ck * ia2 / (d * d);
        y2 = y + hh * v;
        v2 = v + hh * k1v;
        d = y2 - y0;
        if (d <= contact) { stuck = 1; break; }
        k2v = cg - ck * im2 / (d * d);
        y3 = y + hh * v2;
        v3 = v + hh * k2v;
        d = y3 - y0;
        if (d <= contact) { stuck = 1; break; }
        k3v = cg - ck * im2 / (d * d);
        y4 = y + h * v3;
        v4 = v + h * k3v;
        d = y4 - y0;
        if (d <= contact) { stuck = 1; break; }
        k4v = cg - ck * ib2 / (d * d);
        y = y + h6 * (v + 2.0 * v2 + 2.0 * v3 + v4);
        v = v + h6 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v);
        if (y - y0 <= contact) { stuck = 1; break; }
        if (y >= floor_v) {
            y = floor_v;
            v = 0.0;
            on_floor = 1;
            p->floor_contacts += 1;
        }
    }
    if (stuck) {
        y = y0;
        v = 0.0;
        on_floor = 0;
    }
    p->y = y;
    p->v = v;
    p->on_floor = (char)on_floor;
    p->stuck = (char)stuck;
    return 0;
}

int plant_advance(plant_t *p, double e0_s, double e1_s, double u_from, double rate,
                  double dur_s, double u_target)
{
    if (e0_s < dur_s) {
        double seg = e1_s < dur_s ? e1_s : dur_s;
        if (plant_integrate(p, seg - e0_s, u_from + rate * e0_s, rate) < 0) {
            return -1;
        }
        e0_s = seg;
    }
    return e1_s > e0_s ? plant_integrate(p, e1_s - e0_s, u_target, 0.0) : 0;
}

/* The nominal rig (maglev_rt.control.plant.PlantParams): kg, m/s^2, V, V/m, A, A/V, N m^2/A^2 */
#define M_KG 2.12e-2
#define G_M_PER_S2 9.8
#define Y0_V (-7.47)
#define GAMMA_V_PER_M 328.0
#define I0_A 0.514
#define RHO_A_PER_V 0.166
#define K_N_M2_PER_A2 1.2e-4

void plant_nominal(plant_t *p, double k_scale)
{
    memset(p, 0, sizeof *p);
    p->cg = GAMMA_V_PER_M * G_M_PER_S2;
    p->ck = K_N_M2_PER_A2 * k_scale * (GAMMA_V_PER_M * GAMMA_V_PER_M * GAMMA_V_PER_M) / M_KG;
    p->rho = RHO_A_PER_V;
    p->i0 = I0_A;
    p->y0 = Y0_V;
    p->floor_v = 2.5;
    p->max_step_s = 0.0005;
}

double plant_nominal_u(double y_v)
{
    return ((y_v - Y0_V) / GAMMA_V_PER_M * sqrt(M_KG * G_M_PER_S2 / K_N_M2_PER_A2) - I0_A)
        / RHO_A_PER_V;
}
