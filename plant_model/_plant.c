/* Compiled twins of the plants' RK4 steps (plant_model/flexible_joint.py, plant_model/dc_motor_arm.py).
 *
 * Same arithmetic in the same order and parenthesisation as the Python reference code, so that,
 * compiled without floating-point contraction or fast-math (fmu_src/native.py: -ffp-contract=off
 * -fno-fast-math), the results are bit-identical to it (tests/plant/test_native_plant.py). The
 * parameter-derived coefficients are computed in Python (the same expressions as the reference,
 * powers included) and passed in; these functions only integrate. Inputs are validated by the
 * Python callers; each function checks the sizes of its buffers and its sub-step count again, and
 * returns 1 (nothing written) when they are not its own.
 */
#include <math.h>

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

/* Advance x[0..3] in place over h with u held, by `substeps` classical RK4 steps; c holds n_c
 * coefficients, x n_x values. Returns 0, or 1 (sizes or substeps refused, x untouched). */
int nfbc_flexible_joint_step(const double *c, int n_c, double *x, int n_x, double u, double h,
                             int substeps)
{
    if (n_c != FJ_NC || n_x != FJ_NX || substeps < 1) return 1;
    double x1 = x[0], x2 = x[1], x3 = x[2], x4 = x[3];
    const double dt = h / (double)substeps;
    const double half = 0.5 * dt, sixth = dt / 6.0;
    double a1, a2, a3, a4, b1, b2, b3, b4, c1, c2_, c3, c4_, d1, d2, d3, d4;
    for (int s = 0; s < substeps; ++s) {
        fj_f(c, u, x1, x2, x3, x4, &a1, &a2, &a3, &a4);
        fj_f(c, u, x1 + half * a1, x2 + half * a2, x3 + half * a3, x4 + half * a4,
             &b1, &b2, &b3, &b4);
        fj_f(c, u, x1 + half * b1, x2 + half * b2, x3 + half * b3, x4 + half * b4,
             &c1, &c2_, &c3, &c4_);
        fj_f(c, u, x1 + dt * c1, x2 + dt * c2_, x3 + dt * c3, x4 + dt * c4_,
             &d1, &d2, &d3, &d4);
        x1 = x1 + sixth * (a1 + 2.0 * b1 + 2.0 * c1 + d1);
        x2 = x2 + sixth * (a2 + 2.0 * b2 + 2.0 * c2_ + d2);
        x3 = x3 + sixth * (a3 + 2.0 * b3 + 2.0 * c3 + d3);
        x4 = x4 + sixth * (a4 + 2.0 * b4 + 2.0 * c4_ + d4);
    }
    x[0] = x1; x[1] = x2; x[2] = x3; x[3] = x4;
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

/* Advance x[0..2] in place; the reference's numpy expressions, element by element:
 * k2 at x + (0.5 dt) k1, k3 at x + (0.5 dt) k2, k4 at x + dt k3,
 * x + (dt / 6) (((k1 + 2 k2) + 2 k3) + k4). Sizes and return value as above. */
int nfbc_dc_motor_arm_step(const double *c, int n_c, double *x, int n_x, double u, double h,
                           int substeps)
{
    if (n_c != DC_NC || n_x != DC_NX || substeps < 1) return 1;
    const double dt = h / (double)substeps;
    const double half = 0.5 * dt, sixth = dt / 6.0;
    double k1[3], k2[3], k3[3], k4[3], y[3];
    for (int s = 0; s < substeps; ++s) {
        dc_f(c, u, x, k1);
        for (int j = 0; j < 3; ++j) y[j] = x[j] + half * k1[j];
        dc_f(c, u, y, k2);
        for (int j = 0; j < 3; ++j) y[j] = x[j] + half * k2[j];
        dc_f(c, u, y, k3);
        for (int j = 0; j < 3; ++j) y[j] = x[j] + dt * k3[j];
        dc_f(c, u, y, k4);
        for (int j = 0; j < 3; ++j) x[j] = x[j] + sixth * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j]);
    }
    return 0;
}
