/*
 * A small C model of the Feedback maglev plant for the host build (not part of the
 * firmware): eq. (3) of the paper, y'' = gamma g - K i^2 gamma^3 / (m (y - y0)^2) with
 * i = max(rho_i u + i0, 0), RK4 in sub-steps of at most 0.5 ms, a support at
 * y = floor_y (inelastic) and the sphere stuck at y = y0 (the magnet). The same
 * parameters and stops as hal/sim.py; u is held constant between DAC writes (the
 * firmware slews it in 1 ms steps).
 */
#ifndef PLANT_H
#define PLANT_H

typedef struct {
    double m_kg, g, y0_v, gamma_v_per_m, i0_a, rho_i_a_per_v, k;
    double floor_y_v;
    double y_v, v_v_per_s, u_v;
    int on_floor, stuck;
} plant_t;

void plant_init(plant_t *p, double k_scale, double initial_y_v, double initial_u_v);
/* Nominal equilibrium input at y_v (eq. 4), without k_scale. */
double plant_equilibrium_u(const plant_t *p, double y_v, double k_scale);
/* Integrate dt_s seconds with the held input. */
void plant_advance(plant_t *p, double dt_s);

#endif
