/* Compiled kernel of the controller's hot loop (optional; fmu_src/core/kernel.py).
 *
 * The same arithmetic as the numpy reference path, for structures whose first m-1 equations are a
 * known chain (x_i' = f_i + g_i x_(i+1), constant f_i, g_i) and whose last equation is identified:
 *   - ANFIS (2): bell memberships, grid/paired rules, first- or zero-order Sugeno consequents;
 *   - observer (12), optionally extended, RK4 with y interpolated linearly and u held;
 *   - the identified system (4) driven by u alone.
 * No allocation, no global state: every call gets its descriptor and buffers.
 * Build without value-changing optimisations (no -ffast-math, -ffp-contract=off).
 */
#include <math.h>
#include <string.h>
#include <time.h>

#define MAXN 16
#define MAXR 256

/* ANFIS descriptor, flattened (doubles and ints, see kernel.py: _pack_anfis):
 * ints:    P, R, order, nc, then sig[P], nmf[P], combos[R*P], cons_idx[nc-1]
 * doubles: output_scale, then for each premise its nmf (c, a, b) triples, then cons_scale[nc-1] */
typedef struct {
    int P, R, order, nc;
    const int *sig, *nmf, *combos, *cons_idx;
    const double *mf, *cons_scale;
    double output_scale;
} anfis_t;

/* Unpack and check a network reading nx signals: every count within the buffers below (P <= MAXN
 * premises, R <= MAXR rules, nc <= MAXN consequents, MAXR memberships in all), every index within
 * its range. Returns 0, or 1 (refused: nothing may be evaluated). */
static int anfis_unpack(const int *iv, const double *dv, int nx, anfis_t *a)
{
    a->P = iv[0]; a->R = iv[1]; a->order = iv[2]; a->nc = iv[3];
    if (a->P < 0 || a->P > MAXN || a->R < 1 || a->R > MAXR || (a->P == 0 && a->R != 1)
        || (a->order != 0 && a->order != 1) || a->nc < 1 || a->nc > MAXN
        || (a->order == 0 && a->nc != 1))
        return 1;
    a->sig = iv + 4;
    a->nmf = a->sig + a->P;
    a->combos = a->nmf + a->P;
    a->cons_idx = a->combos + a->R * a->P;
    a->output_scale = dv[0];
    a->mf = dv + 1;
    int nmf_total = 0;
    for (int p = 0; p < a->P; ++p) {
        if (a->sig[p] < 0 || a->sig[p] >= nx || a->nmf[p] < 1 || a->nmf[p] > MAXR - nmf_total)
            return 1;
        nmf_total += a->nmf[p];
    }
    for (int r = 0; r < a->R; ++r)
        for (int p = 0; p < a->P; ++p)
            if (a->combos[r * a->P + p] < 0 || a->combos[r * a->P + p] >= a->nmf[p]) return 1;
    if (a->order == 1)
        for (int l = 0; l < a->nc - 1; ++l)
            if (a->cons_idx[l] < 0 || a->cons_idx[l] >= nx) return 1;
    a->cons_scale = a->mf + 3 * nmf_total;
    return 0;
}

static double bell(double x, double c, double a, double b)
{
    double s = (x - c) / a;
    double t = s * s;
    if (t == 0.0) return 1.0;
    if (t > 1e100) return 0.0;
    return 1.0 / (1.0 + (b == 2.0 ? t * t : pow(t, b)));   /* as anfis.bell */
}

static double dot(const double *a, const double *b, int n)
{
    double s = 0.0;
    for (int i = 0; i < n; ++i) s += a[i] * b[i];
    return s;
}

/* Firing strengths W (unnormalised) and their sum S of a network at x, and its consequent inputs
 * q; returns 1 if every firing strength vanishes. */
static int anfis_layers(const anfis_t *a, const double *x, double *W, double *S, double *q)
{
    *S = 0.0;
    if (a->P == 0) {
        W[0] = 1.0;
        *S = 1.0;
    } else {
        double mu[MAXR];
        int base[MAXN], off = 0;
        for (int p = 0; p < a->P; ++p) {       /* memberships of every premise, in order */
            base[p] = off;
            double xv = x[a->sig[p]];
            for (int j = 0; j < a->nmf[p]; ++j) {
                const double *mf = a->mf + 3 * (off + j);
                mu[off + j] = bell(xv, mf[0], mf[1], mf[2]);
            }
            off += a->nmf[p];
        }
        for (int r = 0; r < a->R; ++r) {
            double w = mu[base[0] + a->combos[r * a->P]];
            for (int p = 1; p < a->P; ++p) w *= mu[base[p] + a->combos[r * a->P + p]];
            W[r] = w;
            *S += w;
        }
        if (!(*S > 0.0)) return 1;
    }
    int nc = a->nc;
    if (a->order == 0) {
        q[0] = 1.0;
    } else {
        for (int l = 0; l < nc - 1; ++l) q[l] = x[a->cons_idx[l]] * a->cons_scale[l];
        q[nc - 1] = 1.0;
    }
    return 0;
}

/* ANFIS regressor (rule-major) of a network at x into out; returns 1 if the firing strengths
 * vanish. */
static int anfis_regressor(const anfis_t *a, const double *x, double *out)
{
    double W[MAXR], S, q[MAXN];
    if (anfis_layers(a, x, W, &S, q)) return 1;
    int nc = a->nc;
    for (int r = 0; r < a->R; ++r) {
        double wbar = W[r] / S;
        for (int l = 0; l < nc; ++l) out[r * nc + l] = a->output_scale * (wbar * q[l]);
    }
    return 0;
}

/* value of the network at x with consequents theta (regressor . theta, in the regressor's order);
 * NAN when every firing strength vanishes */
static double anfis_value(const anfis_t *a, const double *x, const double *theta)
{
    double W[MAXR], S, q[MAXN];
    if (anfis_layers(a, x, W, &S, q)) return NAN;
    int nc = a->nc;
    double f = 0.0;
    for (int r = 0; r < a->R; ++r) {
        double wbar = W[r] / S;
        for (int l = 0; l < nc; ++l) f += (a->output_scale * (wbar * q[l])) * theta[r * nc + l];
    }
    return f;
}

/* Model descriptor (doubles): m, n, has_f_net, has_g_net, f_known_m, g_known_m, g_lo, g_hi,
 * f[m-1], g[m-1], gains[n], Jinv[m*m]; the networks come separately. */
typedef struct {
    int m, n, has_f, has_g;
    double f_m, g_m, g_lo, g_hi;
    const double *f, *g, *gain, *Jinv;
    anfis_t fnet, gnet;
    int nf;
} model_t;

/* Unpack and check a model descriptor: 2 <= m < MAXN, n = m or m + 1, the networks as
 * anfis_unpack checks them. Returns 0, or 1 (refused). */
static int model_unpack(const double *dv, const int *fi, const double *fd, const int *gi,
                        const double *gd, model_t *md)
{
    if (!(dv[0] >= 2 && dv[0] <= MAXN - 1 && dv[1] >= dv[0] && dv[1] <= dv[0] + 1)) return 1;
    md->m = (int)dv[0]; md->n = (int)dv[1]; md->has_f = (int)dv[2]; md->has_g = (int)dv[3];
    md->f_m = dv[4]; md->g_m = dv[5]; md->g_lo = dv[6]; md->g_hi = dv[7];
    md->f = dv + 8;
    md->g = md->f + (md->m - 1);
    md->gain = md->g + (md->m - 1);
    md->Jinv = md->gain + md->n;
    md->nf = 0;
    if (md->has_f) {
        if (anfis_unpack(fi, fd, md->m, &md->fnet)) return 1;
        md->nf = md->fnet.R * md->fnet.nc;
    }
    if (md->has_g && anfis_unpack(gi, gd, md->m, &md->gnet)) return 1;
    return 0;
}

/* F_hat(x, u) of the chain model into out[m]; returns 0, or 1 if the networks are undefined */
static int model_F(const model_t *md, const double *x, double u, const double *theta, double *out)
{
    int m = md->m;
    for (int i = 0; i < m - 1; ++i) out[i] = md->f[i] + md->g[i] * x[i + 1];
    double fv = md->f_m, gv = md->g_m;
    if (md->has_f) fv = anfis_value(&md->fnet, x, theta);
    if (md->has_g) {
        gv = anfis_value(&md->gnet, x, theta + md->nf);
        if (gv < md->g_lo) gv = md->g_lo;
        if (gv > md->g_hi) gv = md->g_hi;
    }
    if (isnan(fv) || isnan(gv)) return 1;
    out[m - 1] = fv + gv * u;
    return 0;
}

static int observer_rhs(const model_t *md, const double *xe, double y, double u,
                        const double *theta, double *dx, int open_loop)
{
    int m = md->m, n = md->n;
    double e = open_loop ? 0.0 : y - xe[0];
    double inj[MAXN], F[MAXN];
    for (int i = 0; i < m; ++i) inj[i] = md->gain[i] * e;
    if (n > m) inj[m - 1] += xe[m];
    if (model_F(md, xe, u, theta, F)) return 1;
    for (int i = 0; i < m; ++i) {
        double c = 0.0;
        for (int j = 0; j < m; ++j) c += md->Jinv[i * m + j] * inj[j];
        dx[i] = F[i] + c;
    }
    if (n > m) dx[m] = md->gain[m] * e;
    return 0;
}

/* Observer (12) over one sample: xe[n] in place (open_loop: no output injection, for a missing
 * sample). Returns 0 ok, 1 undefined model, 2 non-finite, 3 descriptor refused. */
int nfbc_observer_advance(const double *dv, const int *fi, const double *fd, const int *gi,
                          const double *gd, const double *theta, double *xe, double y_prev,
                          double y_now, double u, double T, int nsub, int open_loop)
{
    model_t md;
    if (model_unpack(dv, fi, fd, gi, gd, &md) || nsub < 1) return 3;
    int n = md.n;
    double dt = T / nsub, dy = (y_now - y_prev) / nsub;
    double k1[MAXN], k2[MAXN], k3[MAXN], k4[MAXN], xa[MAXN];
    for (int s = 0; s < nsub; ++s) {
        double y0 = y_prev + s * dy;
        if (observer_rhs(&md, xe, y0, u, theta, k1, open_loop)) return 1;
        for (int i = 0; i < n; ++i) xa[i] = xe[i] + 0.5 * dt * k1[i];
        if (observer_rhs(&md, xa, y0 + 0.5 * dy, u, theta, k2, open_loop)) return 1;
        for (int i = 0; i < n; ++i) xa[i] = xe[i] + 0.5 * dt * k2[i];
        if (observer_rhs(&md, xa, y0 + 0.5 * dy, u, theta, k3, open_loop)) return 1;
        for (int i = 0; i < n; ++i) xa[i] = xe[i] + dt * k3[i];
        if (observer_rhs(&md, xa, y0 + dy, u, theta, k4, open_loop)) return 1;
        for (int i = 0; i < n; ++i)
            xe[i] += (dt / 6.0) * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    }
    for (int i = 0; i < n; ++i) if (!isfinite(xe[i])) return 2;
    return 0;
}

/* Identified system (4) over one sample: xi[m] in place. Returns 0 ok, 1 undefined model,
 * 3 descriptor refused. */
int nfbc_model_advance(const double *dv, const int *fi, const double *fd, const int *gi,
                       const double *gd, const double *theta, double *xi, double u, double T,
                       int nsub)
{
    model_t md;
    if (model_unpack(dv, fi, fd, gi, gd, &md) || nsub < 1) return 3;
    int m = md.m;
    double dt = T / nsub;
    double k1[MAXN], k2[MAXN], k3[MAXN], k4[MAXN], xa[MAXN];
    for (int s = 0; s < nsub; ++s) {
        if (model_F(&md, xi, u, theta, k1)) return 1;
        for (int i = 0; i < m; ++i) xa[i] = xi[i] + 0.5 * dt * k1[i];
        if (model_F(&md, xa, u, theta, k2)) return 1;
        for (int i = 0; i < m; ++i) xa[i] = xi[i] + 0.5 * dt * k2[i];
        if (model_F(&md, xa, u, theta, k3)) return 1;
        for (int i = 0; i < m; ++i) xa[i] = xi[i] + dt * k3[i];
        if (model_F(&md, xa, u, theta, k4)) return 1;
        for (int i = 0; i < m; ++i)
            xi[i] += (dt / 6.0) * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    }
    return 0;
}

/* f_hat and clipped g_hat of the last equation at x (outputs of the controller); returns 0, 1
 * undefined, 3 descriptor refused. */
int nfbc_model_last(const double *dv, const int *fi, const double *fd, const int *gi,
                    const double *gd, const double *theta, const double *x, double *fg)
{
    model_t md;
    fg[0] = fg[1] = NAN;
    if (model_unpack(dv, fi, fd, gi, gd, &md)) return 3;
    double fv = md.f_m, gv = md.g_m;
    if (md.has_f) fv = anfis_value(&md.fnet, x, theta);
    if (md.has_g) {
        gv = anfis_value(&md.gnet, x, theta + md.nf);
        if (gv < md.g_lo) gv = md.g_lo;
        if (gv > md.g_hi) gv = md.g_hi;
    }
    fg[0] = fv;
    fg[1] = gv;
    return (isnan(fv) || isnan(gv)) ? 1 : 0;
}

/* ============================================================================================
 * The whole controller step (fast path of Controller.step; kernel.py: FastStep).
 *
 * Covers the ordinary sample of a configuration with filter identification of equation m,
 * analytic backstepping and constant VSC weights, while commissioning (t_k < 0) and tracking
 * (t_k > 0): filters, change test, RLS with eigenvalue bounds, observer, identified system,
 * reference, control law (13)-(15) and the adaptive bound (14). It returns STEP_BAIL, touching
 * nothing, for what it leaves to the Python reference path: the first sample, the start of
 * tracking, a detected change and the restart after it, and any numerical failure (which the
 * Python path then reports with its message).
 * ============================================================================================ */

#define MAXP 64          /* identified parameters */
#ifndef M_PI
#define M_PI 3.14159265358979323846
#endif
#define STEP_OK 0
#define STEP_BAIL 1

/* integer constants (si) */
enum {
    I_M, I_N, I_NSUB, I_NCOMM, I_NEXCITE, I_NP, I_NF, I_NACT, I_NR, I_NW, I_IDENTIFY,
    I_FILTER, I_ADAPT_TRACK, I_NORMALIZE, I_DIRECTIONAL, I_DETECT, I_VSC, I_EXTENDED,
    I_OBS_MODEL_COMM, I_HAS_BOUNDS, I_NHOLDOFF, I_NRESTART, I_F_ID, I_G_ID, I_ACTIVE, I_COUNT
};
/* double constants (sd): scalars first, then offsets (in si) of the arrays */
enum {
    D_T, D_LAM, D_PMIN, D_PMAX, D_TLAM, D_TPMIN, D_TPMAX, D_THR, D_FLOOR, D_ADET, D_RGAIN,
    D_MU, D_GAMMA, D_SIGMA, D_KMIN, D_KMAX, D_GMIN, D_SGAIN, D_UMAX, D_FKNOWN, D_GKNOWN,
    D_COUNT
};
/* array offsets into sd, stored in si after I_COUNT */
enum {
    A_PHIY, A_G0Y, A_G1Y, A_PHIU, A_G0U, A_CMAP, A_LOWER, A_UPPER, A_RA, A_RPHI, A_RGAM,
    A_FZ, A_FXD, A_FNUM, A_WC, A_PRIOR, A_EXC, A_COUNT
};
/* state pointers */
enum { S_XE, S_THETA, S_P, S_WY, S_WU, S_WR, S_K, S_MEM, S_DIAG, S_XI, S_COUNT };
/* scalars in/out */
enum { C_K, C_YPREV, C_U, C_IDLEVEL, C_IDQUIET, C_KCHANGE, C_PHASE, C_PDIM, C_COUNT };


/* Cholesky test: does the symmetric A (n x n) have a Cholesky factor (all pivots > 0)? */
static int cholesky_ok(const double *A, int n, double *L)
{
    for (int j = 0; j < n; ++j) {
        double d = A[j * n + j];
        for (int k = 0; k < j; ++k) d -= L[j * n + k] * L[j * n + k];
        if (!(d > 0.0)) return 0;
        double ljj = sqrt(d);
        L[j * n + j] = ljj;
        for (int i = j + 1; i < n; ++i) {
            double s = A[i * n + j];
            for (int k = 0; k < j; ++k) s -= L[i * n + k] * L[j * n + k];
            L[i * n + j] = s / ljj;
        }
    }
    return 1;
}

/* sqrt(a^2 + b^2): directly when the squares can neither overflow nor underflow, else the C
 * library's hypot (correctly rounded but several times slower, which the QL sweeps notice) */
static double pythag(double a, double b)
{
    double x = fabs(a), y = fabs(b);
    if (x < 1e150 && y < 1e150 && (x == 0.0 || x > 1e-150) && (y == 0.0 || y > 1e-150))
        return sqrt(x * x + y * y);
    return hypot(a, b);
}

/* Eigenvalues w and eigenvectors (rows of V) of the symmetric A (n x n, row-major; destroyed),
 * by Householder reduction to tridiagonal form and the implicit QL algorithm (the EISPACK routines
 * tred2 and tql2; Wilkinson and Reinsch, Handbook for Automatic Computation II, 1971). Returns 1
 * if QL does not converge. */
static int symmetric_eig(double *A, int n, double *w, double *V)
{
    double e[MAXP], *d = w;
#define VV(i, j) V[(i) * n + (j)]
    memcpy(V, A, sizeof(double) * n * n);
    for (int j = 0; j < n; ++j) d[j] = VV(n - 1, j);
    /* tred2: Householder tridiagonalisation, accumulating the transformations in V */
    for (int i = n - 1; i > 0; --i) {
        double scale = 0.0, h = 0.0;
        for (int k = 0; k < i; ++k) scale += fabs(d[k]);
        if (scale == 0.0) {
            e[i] = d[i - 1];
            for (int j = 0; j < i; ++j) {
                d[j] = VV(i - 1, j);
                VV(i, j) = 0.0;
                VV(j, i) = 0.0;
            }
        } else {
            for (int k = 0; k < i; ++k) {
                d[k] /= scale;
                h += d[k] * d[k];
            }
            double f = d[i - 1], g = sqrt(h);
            if (f > 0) g = -g;
            e[i] = scale * g;
            h = h - f * g;
            d[i - 1] = f - g;
            for (int j = 0; j < i; ++j) e[j] = 0.0;
            for (int j = 0; j < i; ++j) {
                f = d[j];
                VV(j, i) = f;
                g = e[j] + VV(j, j) * f;
                for (int k = j + 1; k <= i - 1; ++k) {
                    g += VV(k, j) * d[k];
                    e[k] += VV(k, j) * f;
                }
                e[j] = g;
            }
            f = 0.0;
            for (int j = 0; j < i; ++j) {
                e[j] /= h;
                f += e[j] * d[j];
            }
            double hh = f / (h + h);
            for (int j = 0; j < i; ++j) e[j] -= hh * d[j];
            for (int j = 0; j < i; ++j) {
                f = d[j];
                g = e[j];
                for (int k = j; k <= i - 1; ++k) VV(k, j) -= (f * e[k] + g * d[k]);
                d[j] = VV(i - 1, j);
                VV(i, j) = 0.0;
            }
        }
        d[i] = h;
    }
    for (int i = 0; i < n - 1; ++i) {
        VV(n - 1, i) = VV(i, i);
        VV(i, i) = 1.0;
        double h = d[i + 1];
        if (h != 0.0) {
            for (int k = 0; k <= i; ++k) d[k] = VV(k, i + 1) / h;
            for (int j = 0; j <= i; ++j) {
                double g = 0.0;
                for (int k = 0; k <= i; ++k) g += VV(k, i + 1) * VV(k, j);
                for (int k = 0; k <= i; ++k) VV(k, j) -= g * d[k];
            }
        }
        for (int k = 0; k <= i; ++k) VV(k, i + 1) = 0.0;
    }
    for (int j = 0; j < n; ++j) {
        d[j] = VV(n - 1, j);
        VV(n - 1, j) = 0.0;
    }
    VV(n - 1, n - 1) = 1.0;
    e[0] = 0.0;
    /* from here on V holds the vectors in its rows (contiguous rotations below) */
    for (int i = 0; i < n; ++i)
        for (int j = i + 1; j < n; ++j) {
            double t_ = VV(i, j);
            VV(i, j) = VV(j, i);
            VV(j, i) = t_;
        }
    /* tql2: implicit QL on the tridiagonal (d, e), rotations applied to the rows of V */
    for (int i = 1; i < n; ++i) e[i - 1] = e[i];
    e[n - 1] = 0.0;
    double f = 0.0, tst1 = 0.0;
    const double eps = 2.220446049250313e-16;
    for (int l = 0; l < n; ++l) {
        double t = fabs(d[l]) + fabs(e[l]);
        if (t > tst1) tst1 = t;
        int mm = l;
        while (mm < n - 1 && !(fabs(e[mm]) <= eps * tst1)) ++mm;
        if (mm > l) {
            int iter = 0;
            do {
                if (++iter > 60) return 1;
                double g = d[l];
                double p = (d[l + 1] - g) / (2.0 * e[l]);
                double r = pythag(p, 1.0);
                if (p < 0) r = -r;
                d[l] = e[l] / (p + r);
                d[l + 1] = e[l] * (p + r);
                double dl1 = d[l + 1];
                double h = g - d[l];
                for (int i = l + 2; i < n; ++i) d[i] -= h;
                f += h;
                p = d[mm];
                double c = 1.0, c2 = 1.0, c3 = 1.0, el1 = e[l + 1], s = 0.0, s2 = 0.0;
                for (int i = mm - 1; i >= l; --i) {
                    c3 = c2;
                    c2 = c;
                    s2 = s;
                    g = c * e[i];
                    h = c * p;
                    r = pythag(p, e[i]);
                    e[i + 1] = s * r;
                    s = e[i] / r;
                    c = p / r;
                    p = c * d[i] - s * g;
                    d[i + 1] = h + s * (c * g + s * d[i]);
                    double *vi = V + i * n, *vi1 = V + (i + 1) * n;
                    for (int k = 0; k < n; ++k) {
                        h = vi1[k];
                        vi1[k] = s * vi[k] + c * h;
                        vi[k] = c * vi[k] - s * h;
                    }
                }
                p = -s * s2 * c3 * el1 * e[l] / dl1;
                e[l] = s * p;
                d[l] = c * p;
            } while (fabs(e[l]) > eps * tst1);
        }
        d[l] = d[l] + f;
        e[l] = 0.0;
    }
#undef VV
    for (int i = 0; i < n; ++i) if (!isfinite(w[i])) return 1;
    return 0;
}

/* rls.clip_eigenvalues in place: P symmetrised, its eigenvalues clipped to [pmin, pmax]. */
static int clip_eigenvalues(double *P, int n, double pmin, double pmax)
{
    double S[n * n], L[n * n], V[n * n];      /* n <= MAXP */
    double w[MAXP] = {0}, wc[MAXP];
    for (int i = 0; i < n; ++i)
        for (int j = 0; j < n; ++j) S[i * n + j] = 0.5 * (P[i * n + j] + P[j * n + i]);
    int inside = 1;
    for (int i = 0; i < n * n; ++i) L[i] = S[i];
    for (int i = 0; i < n; ++i) L[i * n + i] = S[i * n + i] - pmin;
    memcpy(V, L, sizeof(double) * n * n);
    inside = cholesky_ok(V, n, L);
    if (inside && isfinite(pmax)) {
        for (int i = 0; i < n * n; ++i) V[i] = -S[i];
        for (int i = 0; i < n; ++i) V[i * n + i] = pmax - S[i * n + i];
        inside = cholesky_ok(V, n, L);
    }
    if (inside) {
        memcpy(P, S, sizeof(double) * n * n);
        return 0;
    }
    memcpy(L, S, sizeof(double) * n * n);
    if (symmetric_eig(L, n, w, V)) return 1;
    double wmin = w[0], wmax = w[0];
    for (int i = 1; i < n; ++i) { if (w[i] < wmin) wmin = w[i]; if (w[i] > wmax) wmax = w[i]; }
    if (wmin >= pmin && wmax <= pmax) {
        memcpy(P, S, sizeof(double) * n * n);
        return 0;
    }
    /* S moved along the eigenvectors whose eigenvalues leave the bounds only */
    int idx[MAXP], nc = 0;
    for (int k = 0; k < n; ++k) {
        double c = w[k] < pmin ? pmin : (w[k] > pmax ? pmax : w[k]);
        if (c != w[k]) { wc[nc] = c - w[k]; idx[nc++] = k; }
    }
    for (int i = 0; i < n; ++i)
        for (int j = 0; j < n; ++j) {
            double q = 0.0;
            for (int c = 0; c < nc; ++c) q += (V[idx[c] * n + i] * wc[c]) * V[idx[c] * n + j];
            L[i * n + j] = S[i * n + j] + q;
        }
    for (int i = 0; i < n; ++i)
        for (int j = 0; j < n; ++j) P[i * n + j] = 0.5 * (L[i * n + j] + L[j * n + i]);
    return 0;
}

/* Exported for tests: clip_eigenvalues on a copy-free n x n P (n <= MAXP). */
int nfbc_clip_eigenvalues(double *P, int n, double pmin, double pmax)
{
    if (n < 1 || n > MAXP) return 1;
    return clip_eigenvalues(P, n, pmin, pmax);
}

/* rls.rls_update on the full or the active subset (act == NULL: all). */
static int rls_update(double *theta, double *P, const double *phi_in, double target, int np_,
                      const int *act, int na, double lam, double pmin, double pmax,
                      const double *lower, const double *upper, int normalize, int directional)
{
    double phi[MAXP], pa[MAXP], Pphi[MAXP];
    double e = target - dot(phi_in, theta, np_);
    for (int i = 0; i < np_; ++i) phi[i] = phi_in[i];
    if (normalize) {
        double ms = sqrt(1.0 + dot(phi_in, phi_in, np_));
        for (int i = 0; i < np_; ++i) phi[i] = phi_in[i] / ms;
        e = e / ms;
    }
    for (int i = 0; i < na; ++i) pa[i] = act ? phi[act[i]] : phi[i];
    for (int i = 0; i < na; ++i) Pphi[i] = dot(P + i * na, pa, na);
    double r = dot(pa, Pphi, na);
    double den = (directional ? 1.0 : lam) + r;
    for (int i = 0; i < na; ++i) {
        double K = Pphi[i] / den;
        theta[act ? act[i] : i] += K * e;
    }
    if (directional) {
        if (r > 1e-12) {
            double eps = lam - (1.0 - lam) / r;
            double coef = eps / (lam * (1.0 + r));
            for (int i = 0; i < na; ++i)
                for (int j = 0; j < na; ++j) P[i * na + j] -= coef * (Pphi[i] * Pphi[j]);
        }
    } else {
        for (int i = 0; i < na; ++i) {
            double K = Pphi[i] / den;
            for (int j = 0; j < na; ++j) {
                P[i * na + j] -= K * Pphi[j];
                P[i * na + j] /= lam;
            }
        }
    }
    if (pmin > 0.0 || isfinite(pmax)) {
        if (clip_eigenvalues(P, na, pmin, pmax)) return 1;
    } else {
        for (int i = 0; i < na; ++i)
            for (int j = i + 1; j < na; ++j) {
                double a = 0.5 * (P[i * na + j] + P[j * na + i]);
                P[i * na + j] = P[j * na + i] = a;
            }
    }
    if (lower)
        for (int i = 0; i < np_; ++i) {
            if (theta[i] < lower[i]) theta[i] = lower[i];
            if (theta[i] > upper[i]) theta[i] = upper[i];
        }
    return 0;
}

static void matvec(const double *A, const double *x, int rows, int cols, double *out)
{
    for (int i = 0; i < rows; ++i) out[i] = dot(A + i * cols, x, cols);
}

/* Optional per-part timing (kc[7] non-NULL: PROF_COUNT accumulators in us, and the number of
 * completed steps last); added only when a step completes. */
enum { PR_FILTERS, PR_REGRESSION, PR_CHANGE, PR_RLS, PR_OBSERVER, PR_IDSYS, PR_CONTROL, PR_COPIES,
       PROF_COUNT };

static double now_us(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec * 1e6 + (double)ts.tv_nsec * 1e-3;
}

#define MARK(part) do { if (prof) { double t_ = now_us(); pr[part] += t_ - t_mark; t_mark = t_; } } while (0)

int nfbc_step(const void *const *kc, double *const *S, double *sc, double y, double r)
{
    double *prof = (double *)kc[7], pr[PROF_COUNT] = {0}, t_mark = prof ? now_us() : 0.0;
    const double *dv = kc[0];
    const int *fi = kc[1], *gi = kc[3];
    const double *fd = kc[2], *gd = kc[4];
    const int *si = kc[5];
    const double *sd = kc[6];
    const int *ao = si + I_COUNT;           /* array offsets */
    model_t md;
    if (model_unpack(dv, fi, fd, gi, gd, &md)) return STEP_BAIL;
    const int m = si[I_M], n = si[I_N], N = m + 1, np_ = si[I_NP];
    /* every count within the buffers below, consistent with the model descriptor */
    const int nfv = si[I_F_ID] ? md.fnet.R * md.fnet.nc : 0;
    const int ngv = si[I_G_ID] ? md.gnet.R * md.gnet.nc : 0;
    if (m != md.m || n != md.n || np_ < 1 || np_ > MAXP || si[I_NF] != nfv || nfv + ngv != np_
        || si[I_F_ID] != md.has_f || si[I_G_ID] != md.has_g
        || si[I_NACT] < 1 || si[I_NACT] > np_ || si[I_NR] < 1 || si[I_NR] > MAXN
        || si[I_NW] < 1 || si[I_NW] > MAXN || si[I_NSUB] < 1 || si[I_NEXCITE] < 0)
        return STEP_BAIL;
    if (si[I_ACTIVE])
        for (int i = 0; i < si[I_NACT]; ++i)
            if (ao[A_COUNT + i] < 0 || ao[A_COUNT + i] >= np_) return STEP_BAIL;
    const double T = sd[D_T];
    if (!(sc[C_K] >= 0.0 && sc[C_K] < 2147483647.0 && sc[C_KCHANGE] >= -1.0
          && sc[C_KCHANGE] < 2147483647.0 && sc[C_IDQUIET] >= 0.0 && sc[C_IDQUIET] < 2147483647.0
          && (sc[C_PHASE] == 0.0 || sc[C_PHASE] == 1.0) && sc[C_PDIM] >= 1.0 && sc[C_PDIM] <= MAXP))
        return STEP_BAIL;                    /* scalars out of range (their int conversions too) */
    const int k = (int)sc[C_K], phase = (int)sc[C_PHASE];
    const int t_idx = k - si[I_NCOMM];
    const int tracking = phase == 1;
    if (k == 0 || t_idx == 0 || (tracking && t_idx < 0) || (!tracking && t_idx > 0)) return STEP_BAIL;
    int k_change = (int)sc[C_KCHANGE];
    if (tracking && k_change >= 0 && k - k_change <= si[I_NRESTART]) return STEP_BAIL;
    const int pdim = tracking ? si[I_NACT] : np_;
    if ((int)sc[C_PDIM] != pdim) return STEP_BAIL;

    /* work copies: nothing in S changes unless the step succeeds */
    double xe[MAXN], theta[MAXP], wy[MAXN], wu[MAXN], wr[MAXN], K[MAXN], mem[MAXN + 1];
    double xi[MAXN], diag[4 * MAXN + 1];
    double P[MAXP * MAXP];
    const int nw = si[I_NW];
    memcpy(xe, S[S_XE], sizeof(double) * n);
    memcpy(theta, S[S_THETA], sizeof(double) * np_);
    memcpy(P, S[S_P], sizeof(double) * pdim * pdim);
    memcpy(wy, S[S_WY], sizeof(double) * N);
    memcpy(wu, S[S_WU], sizeof(double) * N);
    memcpy(wr, S[S_WR], sizeof(double) * si[I_NR]);
    memcpy(K, S[S_K] + (m - 1) * nw, sizeof(double) * nw);
    memcpy(mem, S[S_MEM], sizeof(double) * (m + 1));
    memcpy(diag, S[S_DIAG], sizeof(double) * (4 * m + 1));
    memcpy(xi, S[S_XI], sizeof(double) * m);
    double y_prev = sc[C_YPREV], u_prev = sc[C_U], id_level = sc[C_IDLEVEL];
    int id_quiet = (int)sc[C_IDQUIET];
    MARK(PR_COPIES);

    /* 2-3. filters and identification */
    if (si[I_FILTER]) {
        double tmp[MAXN];
        const double *Phi = sd + ao[A_PHIY], *G0 = sd + ao[A_G0Y], *G1 = sd + ao[A_G1Y];
        matvec(Phi, wy, N, N, tmp);
        for (int i = 0; i < N; ++i) wy[i] = tmp[i] + G0[i] * y_prev + G1[i] * (y - y_prev);
        Phi = sd + ao[A_PHIU]; G0 = sd + ao[A_G0U];
        matvec(Phi, wu, N, N, tmp);
        for (int i = 0; i < N; ++i) wu[i] = tmp[i] + G0[i] * u_prev;
        MARK(PR_FILTERS);
        int identifying = si[I_IDENTIFY] && (tracking ? si[I_ADAPT_TRACK] : k <= si[I_NEXCITE]);
        if (identifying && id_quiet == 0) {
            double v[MAXN + 2], xs[MAXN + 1], phi[MAXP];
            for (int i = 0; i < N; ++i) v[i] = wy[i];
            v[N] = 1.0;
            matvec(sd + ao[A_CMAP], v, m + 1, m + 2, xs);
            double uf = wu[0], target = xs[m];
            int nf = si[I_NF];
            if (si[I_F_ID]) {
                if (anfis_regressor(&md.fnet, xs, phi)) return STEP_BAIL;
            } else {
                target -= sd[D_FKNOWN];
            }
            if (si[I_G_ID]) {
                if (anfis_regressor(&md.gnet, xs, phi + nf)) return STEP_BAIL;
                for (int i = nf; i < np_; ++i) phi[i] = phi[i] * uf;
            } else {
                target -= sd[D_GKNOWN] * uf;
            }
            MARK(PR_REGRESSION);
            if (tracking && si[I_DETECT]) {
                double ms = sqrt(1.0 + dot(phi, phi, np_));
                double e = (target - dot(phi, theta, np_)) / ms;
                double level = isfinite(id_level) ? id_level : e * e;
                double bound = sd[D_THR] * sqrt(level) + sd[D_FLOOR];
                double a = sd[D_ADET];
                double ee = e * e, bb = bound * bound;
                id_level = (1.0 - a) * level + a * (ee < bb ? ee : bb);
                if (fabs(e) > bound && (k_change < 0 || k - k_change > si[I_NHOLDOFF]))
                    return STEP_BAIL;          /* a change: the restart is the Python path's */
            }
            MARK(PR_CHANGE);
            const int *act = (tracking && si[I_ACTIVE]) ? ao + A_COUNT : NULL;
            int rc = rls_update(theta, P, phi, target, np_, act, pdim,
                                tracking ? sd[D_TLAM] : sd[D_LAM],
                                tracking ? sd[D_TPMIN] : sd[D_PMIN],
                                tracking ? sd[D_TPMAX] : sd[D_PMAX],
                                si[I_HAS_BOUNDS] ? sd + ao[A_LOWER] : NULL,
                                si[I_HAS_BOUNDS] ? sd + ao[A_UPPER] : NULL,
                                si[I_NORMALIZE], tracking ? si[I_DIRECTIONAL] : 0);
            if (rc) return STEP_BAIL;
            MARK(PR_RLS);
        }
    }
    /* 4. observer */
    const double *theta_obs = (tracking || si[I_OBS_MODEL_COMM]) ? theta : sd + ao[A_PRIOR];
    if (nfbc_observer_advance(dv, fi, fd, gi, gd, theta_obs, xe, y_prev, y, u_prev, T,
                              si[I_NSUB], 0))
        return STEP_BAIL;
    if (id_quiet > 0) id_quiet -= 1;
    MARK(PR_OBSERVER);
    if (tracking) {
        int finite = 1;
        for (int i = 0; i < m; ++i) finite &= isfinite(xi[i]);
        if (finite) {
            double xn[MAXN];
            memcpy(xn, xi, sizeof(double) * m);
            int rc = nfbc_model_advance(dv, fi, fd, gi, gd, theta, xn, u_prev, T, si[I_NSUB]);
            int ok = rc == 0;
            for (int i = 0; i < m; ++i) ok &= fabs(xn[i]) < 1e6;
            for (int i = 0; i < m; ++i) xi[i] = ok ? xn[i] : NAN;
        }
    }
    MARK(PR_IDSYS);
    /* 5-6. reference and control */
    double fg[2];
    int undefined = nfbc_model_last(dv, fi, fd, gi, gd, theta, xe, fg);
    double u;
    double Knew[MAXN];
    memcpy(Knew, K, sizeof(double) * nw);
    if (t_idx < 0) {
        u = k < si[I_NEXCITE] ? sd[ao[A_EXC] + k] : 0.0;
    } else {
        if (undefined) return STEP_BAIL;
        const int nr = si[I_NR];
        const double *ra = sd + ao[A_RA];
        double jet[2 * MAXN + 2], yd[MAXN + 1];
        int nj = 0;
        for (int i = 0; i < nr; ++i) jet[nj++] = wr[i];
        jet[nj] = sd[D_RGAIN] * r - dot(ra, wr, nr);
        nj++;
        while (nj < m + 1) {
            jet[nj] = -dot(ra, jet + nj - nr, nr);
            nj++;
        }
        for (int i = 0; i <= m; ++i) yd[i] = jet[i];
        double tmp[MAXN];
        matvec(sd + ao[A_RPHI], wr, nr, nr, tmp);
        for (int i = 0; i < nr; ++i) wr[i] = tmp[i] + sd[ao[A_RGAM] + i] * r;
        double sigma_comp = si[I_EXTENDED] ? sd[D_SGAIN] * xe[m] : 0.0;
        const int nv = 2 * m + 2;
        double v[2 * MAXN + 2], z[MAXN], xd[MAXN];
        for (int i = 0; i < m; ++i) v[i] = xe[i];
        for (int i = 0; i <= m; ++i) v[m + i] = yd[i];
        v[nv - 1] = 1.0;
        matvec(sd + ao[A_FZ], v, m, nv, z);
        matvec(sd + ao[A_FXD], v, m, nv, xd);
        double num = dot(sd + ao[A_FNUM], v, nv) - fg[0] - sigma_comp;
        if (si[I_VSC]) {
            const double *wc = sd + ao[A_WC];
            double phi[MAXN], zm = z[m - 1];
            double s = (2.0 / M_PI) * atan(zm / sd[D_MU]);
            for (int j = 0; j < nw; ++j) phi[j] = s * wc[j];
            num -= dot(Knew, phi, nw);
            double scale = (1.0 * T) * sd[D_GAMMA];
            for (int j = 0; j < nw; ++j) {
                Knew[j] += scale * (phi[j] * zm - sd[D_SIGMA] * Knew[j]);
                if (Knew[j] < sd[D_KMIN]) Knew[j] = sd[D_KMIN];
                if (Knew[j] > sd[D_KMAX]) Knew[j] = sd[D_KMAX];
            }
        }
        double g = fg[1], gmin = sd[D_GMIN];
        if (gmin > 0.0 && fabs(g) < gmin) g = g >= 0 ? gmin : -gmin;
        if (g == 0.0) return STEP_BAIL;
        u = num / g;
        for (int i = 0; i < m; ++i) mem[i] = xd[i];
        mem[m] = u;
        if (fabs(u) > sd[D_UMAX]) memcpy(Knew, K, sizeof(double) * nw);   /* anti-windup */
        diag[0] = yd[0];
        for (int i = 0; i < m; ++i) { diag[1 + i] = z[i]; diag[1 + m + i] = xd[i]; }
    }
    if (isfinite(sd[D_UMAX])) {
        double umax = sd[D_UMAX];
        u = u < -umax ? -umax : u;
        u = u > umax ? umax : u;
    }
    if (!isfinite(u)) return STEP_BAIL;
    /* identified diagnostics: known chain, then the identified last equation */
    for (int i = 0; i < m - 1; ++i) { diag[1 + 2 * m + i] = md.f[i]; diag[1 + 3 * m + i] = md.g[i]; }
    diag[1 + 2 * m + m - 1] = fg[0];
    diag[1 + 3 * m + m - 1] = fg[1];

    MARK(PR_CONTROL);
    /* commit */
    memcpy(S[S_XE], xe, sizeof(double) * n);
    memcpy(S[S_THETA], theta, sizeof(double) * np_);
    memcpy(S[S_P], P, sizeof(double) * pdim * pdim);
    memcpy(S[S_WY], wy, sizeof(double) * N);
    memcpy(S[S_WU], wu, sizeof(double) * N);
    memcpy(S[S_WR], wr, sizeof(double) * si[I_NR]);
    memcpy(S[S_K] + (m - 1) * nw, Knew, sizeof(double) * nw);
    memcpy(S[S_MEM], mem, sizeof(double) * (m + 1));
    memcpy(S[S_DIAG], diag, sizeof(double) * (4 * m + 1));
    memcpy(S[S_XI], xi, sizeof(double) * m);
    sc[C_U] = u;
    sc[C_IDLEVEL] = id_level;
    sc[C_IDQUIET] = id_quiet;
    MARK(PR_COPIES);
    if (prof) {
        for (int i = 0; i < PROF_COUNT; ++i) prof[i] += pr[i];
        prof[PROF_COUNT] += 1.0;
    }
    return STEP_OK;
}
