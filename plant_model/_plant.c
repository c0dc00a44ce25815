/* Compiled twins of the plants' RK4 steps (plant_model/flexible_joint.py, plant_model/dc_motor_arm.py).
 *
 * Same arithmetic in the same order and parenthesisation as the Python reference code (the RK4
 * step itself is fmu_src/core/rk4.h, the twin of fmu_src/core/rk4.py), so that,
 * compiled without floating-point contraction or fast-math (fmu_src/native.py: -ffp-contract=off
 * -fno-fast-math), the results are bit-identical to it (tests/plant/test_native_plant.py). The
 * parameter-derived coefficients are computed in Python (the same expressions as the reference,
 * powers included) and passed in; these functions only integrate. Inputs are validated by the
 * Python callers; each function checks the sizes of its buffers and its sub-step count again, and
 * returns 1 (nothing written) when they are not its own.
 */
#include <math.h>

#include "../fmu_src/core/rk4.h"   /* the one RK4 step of the compiled parts */

/* Flexible joint: coefficients c = {k, grav, c2, kr, dr, M, kr2, c4, J} (flexible_joint.step). */
static void fj_f(const double *c, double u, double x1, double x2, double x3, double x4,
                 double *o1, double *o2, double *o3, double *o4)
{
    const double k = c[0], grav = c[1], c2 = c[2], kr = c[3], dr = c[4], M = c[5];
    const double kr2 = c[6], c4 = c[7], J = c[8];
    *o1 = x2;
    *o2 = (-k * x1 - grav * sin(x1) - c2 * x2 + kr * x3 + dr * x4) / M;
    *o3 = x4;
    *o4 = (kr * x1 + dr * x2 - kr2 * x3 - c4 * x4 + u) / J;
}

#define FJ_NC 9
#define FJ_NX 4
#define DC_NC 6
#define DC_NX 3

/* A plant's right-hand side with u held, for nfbc_rk4_step (rk4.h). */
typedef struct {
    const double *c;
    double u;
} plant_stage_t;

static int fj_stage(void *ctx, double node, const double *x, double *dx)
{
    const plant_stage_t *s = ctx;
    (void)node;
    fj_f(s->c, s->u, x[0], x[1], x[2], x[3], &dx[0], &dx[1], &dx[2], &dx[3]);
    return 0;
}

/* Advance x[0..3] in place over h with u held, by `substeps` classical RK4 steps; c holds n_c
 * coefficients, x n_x values. Returns 0, or 1 (sizes or substeps refused, x untouched). */
int nfbc_flexible_joint_step(const double *c, int n_c, double *x, int n_x, double u, double h,
                             int substeps)
{
    if (n_c != FJ_NC || n_x != FJ_NX || substeps < 1) return 1;
    const double dt = h / (double)substeps;
    plant_stage_t st = {c, u};
    for (int s = 0; s < substeps; ++s) nfbc_rk4_step(fj_stage, &st, FJ_NX, x, dt);
    return 0;
}

/* DC-motor arm: coefficients c = {K, b, G = m g l, J_t, R, L} (dc_motor_arm.derivatives). */
static void dc_f(const double *c, double u, const double *x, double *o)
{
    const double K = c[0], b = c[1], G = c[2], J_t = c[3], R = c[4], L = c[5];
    const double th = x[0], om = x[1], i = x[2];
    o[0] = om;
    o[1] = (K * i - b * om - G * sin(th)) / J_t;
    o[2] = (u - R * i - K * om) / L;
}

static int dc_stage(void *ctx, double node, const double *x, double *dx)
{
    const plant_stage_t *s = ctx;
    (void)node;
    dc_f(s->c, s->u, x, dx);
    return 0;
}

/* Advance x[0..2] in place over h with u held (sizes and return value as above). */
int nfbc_dc_motor_arm_step(const double *c, int n_c, double *x, int n_x, double u, double h,
                           int substeps)
{
    if (n_c != DC_NC || n_x != DC_NX || substeps < 1) return 1;
    const double dt = h / (double)substeps;
    plant_stage_t st = {c, u};
    for (int s = 0; s < substeps; ++s) nfbc_rk4_step(dc_stage, &st, DC_NX, x, dt);
    return 0;
}
