/*
 * The simulated Feedback maglev plant, shared by the firmware's host build (main.c) and the
 * Python package's simulated rig (hal/_simplant.c compiles this file in; it is not part of
 * the firmware): eq. (3) of the paper, y'' = cg - ck i^2 / (y - y0)^2 with
 * i = max(rho u + i0, 0) (cg = gamma g, ck = K gamma^3 / m), classical RK4 in sub-steps of
 * at most max_step_s, a support at y = floor_v (inelastic: the sphere rests there while the
 * magnet pulls less than gravity) and the sphere stuck at y = y0 (the magnet) for good.
 *
 * Its reference is tests/plant_reference.py: the same IEEE double operations in the same
 * order, so built without fused multiply-add (-ffp-contract=off) and without fast-math both
 * give the same trajectory to the last bit. A call allocates nothing.
 */
#ifndef PLANT_H
#define PLANT_H

/* Gap (in sensor volts) below which the sphere counts as touching the magnet. */
#define PLANT_MAGNET_CONTACT_V 1e-9

typedef struct {
    double cg, ck, rho, i0, y0, floor_v, max_step_s; /* V/s^2, V^3/(A^2 s^2), A/V, A, V, V, s */
    double y, v;                                     /* sensor volts, V/s */
    char on_floor, stuck;
    long long substeps, floor_contacts;
} plant_t;

/* The nominal rig (maglev_rt.control.plant.PlantParams) into *p, at rest at y = 0 off its
 * support (floor 2.5 V, 0.5 ms sub-steps), its magnet constant K times k_scale; and the
 * nominal equilibrium input at y_v (eq. 4, without k_scale), V. The host build's and the
 * QEMU board's plant. */
void plant_nominal(plant_t *p, double k_scale);
double plant_nominal_u(double y_v);

/* RK4 over dt_s seconds with the input u0 + rate * s (s from 0, V and V/s): 0, or -1 (the
 * state unchanged) when dt_s / max_step_s gives no finite step count up to 1e15. */
int plant_integrate(plant_t *p, double dt_s, double u0, double rate);
/* From e0_s to e1_s (s since the command) under the driver's ramp from u_from at rate V/s
 * until dur_s, then u_target; split at the ramp's end. 0, or -1 as plant_integrate. */
int plant_advance(plant_t *p, double e0_s, double e1_s, double u_from, double rate,
                  double dur_s, double u_target);

#endif
