/* Classical fourth-order Runge-Kutta, one step, written once for the compiled parts: the
 * controller's kernel (fmu_src/core/_kernel.c: observer (12), identified system (4)) and the
 * plants' steps (plant_model/_plant.c). The twin of fmu_src/core/rk4.py: the same operations in
 * the same order,
 *     k2 = f(1/2, x + (dt/2) k1), k3 = f(1/2, x + (dt/2) k2), k4 = f(1, x + dt k3),
 *     x + (dt/6) (((k1 + 2 k2) + 2 k3) + k4),
 * so that, compiled without floating-point contraction (fmu_src/native.py), the results are
 * bit-identical to the Python code. Header only: each C file including it has its own copy. */
#ifndef NFBC_RK4_H
#define NFBC_RK4_H

#define NFBC_RK4_MAXN 16   /* largest state of one step (the stage buffers live on the stack) */

/* Right-hand side: dx[n] = f(x[n]) at the stage's node c (its fraction of the step: 0, 0.5, 0.5,
 * 1; an integrand whose inputs vary over the step reads them there). Returns 0, or non-zero to
 * stop the step. */
typedef int (*nfbc_rk4_rhs)(void *ctx, double c, const double *x, double *dx);

/* Advance x[n] in place by one step dt. Returns 0; -1 when n is not in [1, NFBC_RK4_MAXN]; or
 * what f returned when it stopped the step. x is written only when the step completes. */
static int nfbc_rk4_step(nfbc_rk4_rhs f, void *ctx, int n, double *x, double dt)
{
    double k1[NFBC_RK4_MAXN], k2[NFBC_RK4_MAXN], k3[NFBC_RK4_MAXN], k4[NFBC_RK4_MAXN];
    double xa[NFBC_RK4_MAXN];
    const double half = 0.5 * dt, sixth = dt / 6.0;
    int rc;
    if (n < 1 || n > NFBC_RK4_MAXN) return -1;
    if ((rc = f(ctx, 0.0, x, k1)) != 0) return rc;
    for (int i = 0; i < n; ++i) xa[i] = x[i] + half * k1[i];
    if ((rc = f(ctx, 0.5, xa, k2)) != 0) return rc;
    for (int i = 0; i < n; ++i) xa[i] = x[i] + half * k2[i];
    if ((rc = f(ctx, 0.5, xa, k3)) != 0) return rc;
    for (int i = 0; i < n; ++i) xa[i] = x[i] + dt * k3[i];
    if ((rc = f(ctx, 1.0, xa, k4)) != 0) return rc;
    for (int i = 0; i < n; ++i) x[i] = x[i] + sixth * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    return 0;
}

#endif
