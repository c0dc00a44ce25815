/* Compiled kernel of the controller's hot loop (optional; fmu_src/core/kernel.py).
 *
 * The same arithmetic as the numpy reference path, for structures whose first m-1 equations are a
 * known chain (x_i' = f_i + g_i x_(i+1), constant f_i, g_i) and whose last equation is identified:
 *   - ANFIS (2): bell memberships, grid/paired rules, first- or zero-order Sugeno consequents;
 *   - observer (12), optionally extended, RK4 with y interpolated linearly and u held;
 *   - the identified system (4) driven by u alone;
 *   - the controller's whole ordinary step (nfbc_step, below);
 *   - for the exact-model baseline, the last equation of a plant's exact normal form instead of
 *     the identified one (the flexible joint, the DC-motor arm; told their parameters).
 * No allocation, no global state: every call gets its descriptors and buffers.
 * Build without value-changing optimisations (no -ffast-math, -ffp-contract=off).
 *
 * Memory safety. The data layouts are declared once, here, by the field lists below (X macros):
 * they generate the structs and the tables nfbc_layout() exports, from which kernel.py builds its
 * ctypes mirrors and checks their sizes and offsets when it loads the library. Every buffer has a
 * fixed capacity (MAXN, MAXR, MAXP) or comes with its length; every entry point checks every count
 * and index it is given against them before it reads or writes anything, and refuses (returns a
 * code; nfbc_step declines and the numpy path runs) when one is out of range.
 *
 * Why one file of about 1200 lines: it is one concern, the compiled twin of the controller's
 * ordinary sample, built and loaded as one unit by fmu_src/native.py (one source, one build id,
 * one library whose layout tables kernel.py checks). Its parts -- the declared layouts, the ANFIS,
 * the exact plant models of the exact-model baseline, the observer and identified system (their
 * RK4 step is the shared rk4.h), the RLS and the one-call step -- are sections below, each used
 * only by the next; split into several translation units they would need headers re-declaring
 * the layouts this file declares once (the exact models' told parameters are such a layout).
 */
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>
#include <time.h>

#include "rk4.h"

#define MAXN 16          /* states, premises, consequents, reference order, VSC weights */
_Static_assert(MAXN <= NFBC_RK4_MAXN, "the observer's state fits one RK4 step (rk4.h)");
#define MAXR 256         /* rules of one network, and memberships of one network in all */
#define MAXP 64          /* identified parameters of the one-call step */
#define MAXV (2 * MAXN + 2)  /* the affine forms' variables: x_hat (m), y_d..y_d^(m), 1 */
#define MAXPL 16         /* told parameters of an exact plant model */

/* ---- declared layouts ------------------------------------------------------------------------
 * X(name) for scalars, X(name, capacity) for arrays; int32_t and double fields. */

/* One ANFIS network (kernel.py packs it): P premises reading signals sig[P] (0-based) with nmf[P]
 * membership functions whose (c, a, b) triples are mf[3 * sum(nmf)], premise by premise; R rules,
 * combos[R * P] the function of each premise in each rule; nc consequents per rule, the first nc - 1
 * of order-1 networks the signals cons_idx scaled by cons_scale, the last the constant 1. */
#define NFBC_ANFIS_INTS(X) X(P) X(R) X(order) X(nc)
#define NFBC_ANFIS_INT_ARRAYS(X) X(sig, MAXN) X(nmf, MAXN) X(combos, MAXR * MAXN) X(cons_idx, MAXN)
#define NFBC_ANFIS_DOUBLES(X) X(output_scale)
#define NFBC_ANFIS_DOUBLE_ARRAYS(X) X(mf, 3 * MAXR) X(cons_scale, MAXN)

/* The model of a known chain with the last equation identified: m, n (m + 1 with sigma_hat),
 * has_f, has_g (f_m, g_m identified), known f_m, g_m otherwise, bounds of g_m, the chain's f[m-1],
 * g[m-1], observer gains gain[n], Jinv[m * m] (row-major); the networks fnet, gnet.
 * kind: which last equation the observer, the identified system and the control law use: the
 * identified one (KIND_identified), or a plant's exact normal form (the exact-model baseline, below),
 * whose n_plant told parameters are plant[], in the order its parameter list declares; the
 * identification and the identified f_hat, g_hat (diagnostics) use the networks in either case. */
#define NFBC_MODEL_INTS(X) X(m) X(n) X(has_f) X(has_g) X(kind) X(n_plant)
#define NFBC_MODEL_DOUBLES(X) X(f_m) X(g_m) X(g_lo) X(g_hi)
#define NFBC_MODEL_DOUBLE_ARRAYS(X) \
    X(f, MAXN) X(g, MAXN) X(gain, MAXN) X(Jinv, MAXN * MAXN) X(plant, MAXPL)

/* The exact models' kinds X(name, order) (their ids are their positions), and each plant's told
 * parameters X(name, rule): rule 1 must be > 0, 0 must be >= 0 (every one finite); the names and
 * rules of plant_model's FlexibleJointParams (Table 1) and DcMotorArmParams. */
#define NFBC_MODEL_KINDS(X) X(identified, 0) X(flexible_joint, 4) X(dc_motor_arm, 3)
#define NFBC_FLEXIBLE_JOINT_PARAMS(X) \
    X(a, 1) X(b, 0) X(J_m, 1) X(J_s, 1) X(J_l, 1) X(J_p, 0) X(m_l, 1) X(m_p, 0) X(k, 1) X(d, 0) \
    X(c_m, 0) X(c_l, 0) X(r, 1) X(g, 0)
#define NFBC_DC_MOTOR_ARM_PARAMS(X) X(J, 1) X(b, 0) X(K, 1) X(R, 1) X(L, 1) X(m, 0) X(l, 0) X(g, 0)

/* Constants of the one-call step (kernel.py: FastStep). The arrays are row-major and dense (an
 * N x N matrix in the first N * N entries, N = m + 1); active[n_act] are parameter indices;
 * excitation points to n_excitation >= n_excite samples. */
#define NFBC_STEP_INTS(X) \
    X(m) X(n) X(nsub) X(n_comm) X(n_excite) X(n_params) X(nf) X(n_act) X(n_ref) X(n_w) \
    X(identify) X(filter) X(adapt_tracking) X(normalize) X(directional) X(detect) X(vsc) \
    X(extended) X(obs_model_comm) X(has_bounds) X(n_holdoff) X(n_restart) X(f_identified) \
    X(g_identified) X(has_active) X(n_excitation)
#define NFBC_STEP_DOUBLES(X) \
    X(T) X(lam) X(p_min) X(p_max) X(track_lam) X(track_p_min) X(track_p_max) X(threshold) \
    X(floor) X(a_det) X(ref_gain) X(mu) X(Gamma) X(sigma) X(K_min) X(K_max) X(g_min) \
    X(sigma_gain) X(u_max) X(f_known) X(g_known)
#define NFBC_STEP_DOUBLE_ARRAYS(X) \
    X(Phi_y, MAXN * MAXN) X(G0_y, MAXN) X(G1_y, MAXN) X(Phi_u, MAXN * MAXN) X(G0_u, MAXN) \
    X(C, MAXN * (MAXN + 1)) X(lower, MAXP) X(upper, MAXP) X(ref_a, MAXN) \
    X(ref_Phi, MAXN * MAXN) X(ref_Gam, MAXN) X(form_z, MAXN * MAXV) X(form_xd, MAXN * MAXV) \
    X(form_num, MAXV) X(w_const, MAXN) X(theta_prior, MAXP)
#define NFBC_STEP_INT_ARRAYS(X) X(active, MAXP)
#define NFBC_STEP_POINTERS(X) X(excitation)

/* The controller state's arrays the step reads and, when it succeeds, writes: a pointer and the
 * number of doubles it holds for each. */
#define NFBC_STATE_ARRAYS(X) X(xe) X(theta) X(P) X(wy) X(wu) X(wr) X(K) X(mem) X(diag) X(xi)

/* The step's scalars in and out, a double array in this order. */
#define NFBC_SCALARS(X) X(k) X(y_prev) X(u) X(id_level) X(id_quiet) X(k_change) X(phase) X(p_dim)

#define INT_FIELD(name) int32_t name;
#define DOUBLE_FIELD(name) double name;
#define INT_ARRAY_FIELD(name, cap) int32_t name[cap];
#define DOUBLE_ARRAY_FIELD(name, cap) double name[cap];
#define POINTER_FIELD(name) const double *name;
#define STATE_POINTER_FIELD(name) double *name;
#define STATE_LENGTH_FIELD(name) int32_t n_##name;

typedef struct {
    NFBC_ANFIS_INTS(INT_FIELD)
    NFBC_ANFIS_INT_ARRAYS(INT_ARRAY_FIELD)
    NFBC_ANFIS_DOUBLES(DOUBLE_FIELD)
    NFBC_ANFIS_DOUBLE_ARRAYS(DOUBLE_ARRAY_FIELD)
} nfbc_anfis;

typedef struct {
    NFBC_MODEL_INTS(INT_FIELD)
    NFBC_MODEL_DOUBLES(DOUBLE_FIELD)
    NFBC_MODEL_DOUBLE_ARRAYS(DOUBLE_ARRAY_FIELD)
    nfbc_anfis fnet, gnet;
} nfbc_model;

typedef struct {
    NFBC_STEP_INTS(INT_FIELD)
    NFBC_STEP_DOUBLES(DOUBLE_FIELD)
    NFBC_STEP_DOUBLE_ARRAYS(DOUBLE_ARRAY_FIELD)
    NFBC_STEP_INT_ARRAYS(INT_ARRAY_FIELD)
    NFBC_STEP_POINTERS(POINTER_FIELD)
} nfbc_step_consts;

typedef struct {
    NFBC_STATE_ARRAYS(STATE_POINTER_FIELD)
    NFBC_STATE_ARRAYS(STATE_LENGTH_FIELD)
} nfbc_state;

#define SCALAR_INDEX(name) C_##name,
enum { NFBC_SCALARS(SCALAR_INDEX) C_COUNT };
#define KIND_INDEX(name, order) KIND_##name,
enum { NFBC_MODEL_KINDS(KIND_INDEX) KIND_COUNT };
#define FJ_INDEX(name, rule) FJ_##name,
enum { NFBC_FLEXIBLE_JOINT_PARAMS(FJ_INDEX) FJ_COUNT };
#define DC_INDEX(name, rule) DC_##name,
enum { NFBC_DC_MOTOR_ARM_PARAMS(DC_INDEX) DC_COUNT };
_Static_assert(FJ_COUNT <= MAXPL && DC_COUNT <= MAXPL, "the told parameters fit the descriptor");

/* ---- the layout tables (nfbc_layout) ----------------------------------------------------------
 * kind: 'i' int32, 'd' double, 'p' pointer to double, 'a' nfbc_anfis (nested), 'x' index into the
 * scalars array, 'k' a capacity (its value in count); count: elements (1 for scalars). */
typedef struct {
    const char *name;
    int32_t kind, offset, count;
} nfbc_field;

#define T_INT(name) {#name, 'i', (int32_t)offsetof(LAYOUT_T, name), 1},
#define T_DOUBLE(name) {#name, 'd', (int32_t)offsetof(LAYOUT_T, name), 1},
#define T_INT_ARRAY(name, cap) {#name, 'i', (int32_t)offsetof(LAYOUT_T, name), cap},
#define T_DOUBLE_ARRAY(name, cap) {#name, 'd', (int32_t)offsetof(LAYOUT_T, name), cap},
#define T_POINTER(name) {#name, 'p', (int32_t)offsetof(LAYOUT_T, name), 1},
#define T_LENGTH(name) {"n_" #name, 'i', (int32_t)offsetof(LAYOUT_T, n_##name), 1},
#define T_SCALAR(name) {#name, 'x', (int32_t)(C_##name * sizeof(double)), 1},
#define END {0, 0, 0, 0}

#define LAYOUT_T nfbc_anfis
static const nfbc_field anfis_fields[] = {
    NFBC_ANFIS_INTS(T_INT) NFBC_ANFIS_INT_ARRAYS(T_INT_ARRAY) NFBC_ANFIS_DOUBLES(T_DOUBLE)
    NFBC_ANFIS_DOUBLE_ARRAYS(T_DOUBLE_ARRAY) END};
#undef LAYOUT_T
#define LAYOUT_T nfbc_model
static const nfbc_field model_fields[] = {
    NFBC_MODEL_INTS(T_INT) NFBC_MODEL_DOUBLES(T_DOUBLE) NFBC_MODEL_DOUBLE_ARRAYS(T_DOUBLE_ARRAY)
    {"fnet", 'a', (int32_t)offsetof(nfbc_model, fnet), 1},
    {"gnet", 'a', (int32_t)offsetof(nfbc_model, gnet), 1}, END};
#undef LAYOUT_T
#define LAYOUT_T nfbc_step_consts
static const nfbc_field step_fields[] = {
    NFBC_STEP_INTS(T_INT) NFBC_STEP_DOUBLES(T_DOUBLE) NFBC_STEP_DOUBLE_ARRAYS(T_DOUBLE_ARRAY)
    NFBC_STEP_INT_ARRAYS(T_INT_ARRAY) NFBC_STEP_POINTERS(T_POINTER) END};
#undef LAYOUT_T
#define LAYOUT_T nfbc_state
static const nfbc_field state_fields[] = {
    NFBC_STATE_ARRAYS(T_POINTER) NFBC_STATE_ARRAYS(T_LENGTH) END};
#undef LAYOUT_T
static const nfbc_field scalar_fields[] = {NFBC_SCALARS(T_SCALAR) END};
static const nfbc_field capacities[] = {
    {"MAXN", 'k', 0, MAXN}, {"MAXR", 'k', 0, MAXR}, {"MAXP", 'k', 0, MAXP}, END};
/* (MAXPL is the model layout's count of plant[]) */
/* kinds: offset the id, count the order (0: any); a plant's parameters: kind 'P' (> 0) or 'N'
 * (>= 0), offset the byte offset in plant[] */
#define T_KIND(name, order) {#name, 'm', KIND_##name, order},
static const nfbc_field kind_fields[] = {NFBC_MODEL_KINDS(T_KIND) END};
static const nfbc_field flexible_joint_fields[] = {
#define PL_T(name, rule) {#name, (rule) ? 'P' : 'N', (int32_t)(FJ_##name * sizeof(double)), 1},
    NFBC_FLEXIBLE_JOINT_PARAMS(PL_T) END};
#undef PL_T
static const nfbc_field dc_motor_arm_fields[] = {
#define PL_T(name, rule) {#name, (rule) ? 'P' : 'N', (int32_t)(DC_##name * sizeof(double)), 1},
    NFBC_DC_MOTOR_ARM_PARAMS(PL_T) END};
#undef PL_T

/* The table of one layout ("anfis", "model", "step", "state", "scalars", "capacities", "kinds", or
 * a plant's told parameters "flexible_joint", "dc_motor_arm"), ended by a NULL name, and the size
 * of its struct in *size (a plant's: its number of parameters); for "field", NULL and the size of
 * a table entry; NULL and 0 for another name. */
const nfbc_field *nfbc_layout(const char *which, int32_t *size)
{
    static const struct { const char *name; const nfbc_field *fields; int32_t size; } all[] = {
        {"anfis", anfis_fields, sizeof(nfbc_anfis)}, {"model", model_fields, sizeof(nfbc_model)},
        {"step", step_fields, sizeof(nfbc_step_consts)}, {"state", state_fields, sizeof(nfbc_state)},
        {"scalars", scalar_fields, C_COUNT * sizeof(double)}, {"capacities", capacities, 0},
        {"kinds", kind_fields, 0}, {"flexible_joint", flexible_joint_fields, FJ_COUNT},
        {"dc_motor_arm", dc_motor_arm_fields, DC_COUNT},
        {"field", NULL, sizeof(nfbc_field)}};
    for (size_t i = 0; i < sizeof all / sizeof all[0]; ++i)
        if (strcmp(which, all[i].name) == 0) {
            *size = all[i].size;
            return all[i].fields;
        }
    *size = 0;
    return NULL;
}

/* ---- checked views of the descriptors ---------------------------------------------------------- */

/* A network as the evaluation below reads it */
typedef struct {
    int P, R, order, nc;
    const int32_t *sig, *nmf, *combos, *cons_idx;
    const double *mf, *cons_scale;
    double output_scale;
} anfis_t;

/* View of a network reading nx signals, after checking every count against the capacities (P <=
 * MAXN premises, R <= MAXR rules, nc <= MAXN consequents, MAXR memberships in all) and every index
 * against its range. Returns 0, or 1 (refused: nothing may be evaluated). */
static int anfis_view(const nfbc_anfis *src, int nx, anfis_t *a)
{
    a->P = src->P; a->R = src->R; a->order = src->order; a->nc = src->nc;
    if (a->P < 0 || a->P > MAXN || a->R < 1 || a->R > MAXR || (a->P == 0 && a->R != 1)
        || (a->order != 0 && a->order != 1) || a->nc < 1 || a->nc > MAXN
        || (a->order == 0 && a->nc != 1) || (a->P > 0 && a->R > MAXR * MAXN / a->P))
        return 1;
    a->sig = src->sig; a->nmf = src->nmf; a->combos = src->combos; a->cons_idx = src->cons_idx;
    a->output_scale = src->output_scale;
    a->mf = src->mf; a->cons_scale = src->cons_scale;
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

/* ---- exact plant models (the exact-model baseline) ---------------------------------------------
 * The last normal-form equation zeta_m' = alpha(zeta) + beta u of a plant told its parameters:
 * the arithmetic of plant_model/normal_form.py:exact_model (flexible joint) and
 * plant_model/dc_motor_arm.py:exact_model, operation for operation in the same order (with no
 * contraction: the same bits). The constants are derived from the told parameters when a
 * descriptor is viewed (plant_view), the state-dependent part per call (*_law). */

/* the flexible joint's constants (names of exact_model) */
typedef struct {
    double k, G, M, c, kr, dr, kr2, c4, J, g2, g3, g4, a12, a21, a11, a22, det, beta;
} fj_t;

/* the DC-motor arm's constants: K, b, m g l, J_t, R, L and beta */
typedef struct {
    double K, b, G, J_t, R, L, beta;
} dc_t;

/* fj_t of the told parameters p[FJ_COUNT]; 0, or 1 when a derived quantity is not usable (an
 * inertia, det or beta not finite and non-zero) */
static int fj_view(const double *p, fj_t *q)
{
    double k = p[FJ_k], d = p[FJ_d], r = p[FJ_r];
    /* M = m_l a^2 + J_l + m_p b^2 + J_p, J_eq = J_m + J_s / r^2 (FlexibleJointParams) */
    double M = p[FJ_m_l] * pow(p[FJ_a], 2.0) + p[FJ_J_l] + p[FJ_m_p] * pow(p[FJ_b], 2.0)
               + p[FJ_J_p];
    double J = p[FJ_J_m] + p[FJ_J_s] / pow(r, 2.0);
    q->k = k; q->M = M; q->J = J;
    q->G = (p[FJ_m_l] * p[FJ_a] + p[FJ_m_p] * p[FJ_b]) * p[FJ_g];
    q->c = p[FJ_c_l] + d;
    q->kr = k / r; q->dr = d / r; q->kr2 = k / pow(r, 2.0); q->c4 = p[FJ_c_m] + d / pow(r, 2.0);
    q->g2 = -q->c / M; q->g3 = q->kr / M; q->g4 = q->dr / M;
    double j3 = -q->kr2 / J, j4 = -q->c4 / J;
    q->a11 = q->kr; q->a12 = q->dr; q->a21 = q->g4 * j3; q->a22 = q->g3 + q->g4 * j4;
    q->det = q->a11 * q->a22 - q->a12 * q->a21;
    q->beta = (q->g2 * (q->dr / M) + q->g3 * 1.0 + q->g4 * j4) / J;
    return !(M > 0.0 && isfinite(M) && J > 0.0 && isfinite(J) && isfinite(q->G) && isfinite(q->c)
             && isfinite(q->c4) && isfinite(q->det) && q->det != 0.0 && isfinite(q->beta)
             && q->beta != 0.0);
}

static void fj_law(const fj_t *q, const double *zeta, double *fg)
{
    const double k = q->k, G = q->G, M = q->M, c = q->c, kr = q->kr, dr = q->dr, kr2 = q->kr2,
                 c4 = q->c4, J = q->J, g2 = q->g2, g3 = q->g3, g4 = q->g4;
    double z1 = zeta[0], z2 = zeta[1], z3 = zeta[2], z4 = zeta[3];
    double s1 = sin(z1), c1 = cos(z1);
    double g1 = (-k - G * c1) / M;
    double R1 = M * z3 + k * z1 + G * s1 + c * z2;
    double R2 = z4 - g1 * z2 - g2 * z3 - g4 * (kr * z1 + dr * z2) / J;
    double x3 = (R1 * q->a22 - q->a12 * R2) / q->det;
    double x4 = (q->a11 * R2 - q->a21 * R1) / q->det;
    double xd2 = (-k * z1 - G * s1 - c * z2 + kr * x3 + dr * x4) / M;
    double xd4 = (kr * z1 + dr * z2 - kr2 * x3 - c4 * x4) / J;
    double f2 = g1 * z2 + g2 * xd2 + g3 * x4 + g4 * xd4;
    double r4 = (kr * z2 + dr * xd2 - kr2 * x4 - c4 * xd4) / J;
    fg[0] = (G * s1 / M) * z2 * z2 + g1 * xd2 + g2 * f2 + g3 * xd4 + g4 * r4;
    fg[1] = q->beta;
}

/* dc_t of the told parameters p[DC_COUNT]; 0, or 1 (J_t or beta not finite and non-zero) */
static int dc_view(const double *p, dc_t *q)
{
    q->K = p[DC_K]; q->b = p[DC_b]; q->R = p[DC_R]; q->L = p[DC_L];
    q->G = p[DC_m] * p[DC_g] * p[DC_l];
    q->J_t = p[DC_J] + p[DC_m] * pow(p[DC_l], 2.0);
    q->beta = q->K / (q->J_t * q->L);
    return !(q->J_t > 0.0 && isfinite(q->J_t) && isfinite(q->G) && isfinite(q->beta)
             && q->beta != 0.0);
}

static void dc_law(const dc_t *q, const double *zeta, double *fg)
{
    double th = zeta[0], om = zeta[1], a = zeta[2];
    double i = (q->J_t * a + q->b * om + q->G * sin(th)) / q->K;
    fg[0] = (q->K * (-q->R * i - q->K * om) / q->L - q->b * a - q->G * cos(th) * om) / q->J_t;
    fg[1] = q->beta;
}

/* Check a kind's told parameters p[n] against its declared rules and derive its constants into
 * fj or dc. Returns 0; or 1 with *bad the index of the first parameter out of range (not finite,
 * or not > 0 / >= 0 as declared), or -1 when every parameter is in range but a derived quantity
 * is not usable, or -2 for an unknown kind or a wrong number of parameters. */
static int plant_view(int kind, const double *p, int n, fj_t *fj, dc_t *dc, int *bad)
{
    static const signed char fj_rule[] = {
#define RULE(name, rule) rule,
        NFBC_FLEXIBLE_JOINT_PARAMS(RULE)
    }, dc_rule[] = {NFBC_DC_MOTOR_ARM_PARAMS(RULE)
#undef RULE
    };
    const signed char *rule = kind == KIND_flexible_joint ? fj_rule
                              : kind == KIND_dc_motor_arm ? dc_rule : NULL;
    int count = kind == KIND_flexible_joint ? FJ_COUNT : kind == KIND_dc_motor_arm ? DC_COUNT : -1;
    *bad = -2;
    if (rule == NULL || n != count) return 1;
    for (int i = 0; i < n; ++i)
        if (!isfinite(p[i]) || (rule[i] ? !(p[i] > 0.0) : !(p[i] >= 0.0))) {
            *bad = i;
            return 1;
        }
    *bad = -1;
    if (kind == KIND_flexible_joint ? fj_view(p, fj) : dc_view(p, dc)) return 1;
    *bad = 0;
    return 0;
}

/* The model as the evaluation below reads it */
typedef struct {
    int m, n, has_f, has_g, kind;
    double f_m, g_m, g_lo, g_hi;
    const double *f, *g, *gain, *Jinv;
    anfis_t fnet, gnet;
    int nf, ng;          /* parameters of each network: theta = [f's, g's] */
    fj_t fj;             /* kind flexible_joint: its constants */
    dc_t dc;             /* kind dc_motor_arm */
} model_t;

/* View of a model descriptor after checking it: 2 <= m < MAXN, n = m or m + 1, the networks as
 * anfis_view checks them (reading the m states). Returns 0, or 1 (refused). */
static int model_view(const nfbc_model *src, model_t *md)
{
    static const int order[] = {
#define KIND_ORDER(name, order) order,
        NFBC_MODEL_KINDS(KIND_ORDER)
#undef KIND_ORDER
    };
    if (src == NULL || src->m < 2 || src->m > MAXN - 1 || src->n < src->m || src->n > src->m + 1
        || (src->has_f != 0 && src->has_f != 1) || (src->has_g != 0 && src->has_g != 1)
        || src->kind < 0 || src->kind >= KIND_COUNT
        || (src->kind != KIND_identified && src->m != order[src->kind]))
        return 1;
    md->m = src->m; md->n = src->n; md->has_f = src->has_f; md->has_g = src->has_g;
    md->kind = src->kind;
    if (md->kind != KIND_identified) {
        int bad;
        /* the chain of the exact normal form: zeta_i' = zeta_(i+1) (i < m) */
        for (int i = 0; i < md->m - 1; ++i)
            if (src->f[i] != 0.0 || src->g[i] != 1.0) return 1;
        if (src->n_plant < 0 || src->n_plant > MAXPL
            || plant_view(md->kind, src->plant, src->n_plant, &md->fj, &md->dc, &bad))
            return 1;
    }
    md->f_m = src->f_m; md->g_m = src->g_m; md->g_lo = src->g_lo; md->g_hi = src->g_hi;
    md->f = src->f; md->g = src->g; md->gain = src->gain; md->Jinv = src->Jinv;
    md->nf = md->ng = 0;
    if (md->has_f) {
        if (anfis_view(&src->fnet, md->m, &md->fnet)) return 1;
        md->nf = md->fnet.R * md->fnet.nc;
    }
    if (md->has_g) {
        if (anfis_view(&src->gnet, md->m, &md->gnet)) return 1;
        md->ng = md->gnet.R * md->gnet.nc;
    }
    return 0;
}

/* f_hat_m(x), g_hat_m(x) of the last equation into fg[2] (g clipped to its bounds); returns 0, or 1
 * if the networks are undefined */
static int model_last(const model_t *md, const double *theta, const double *x, double *fg)
{
    double fv = md->f_m, gv = md->g_m;
    if (md->has_f) fv = anfis_value(&md->fnet, x, theta);
    if (md->has_g) {
        gv = anfis_value(&md->gnet, x, theta + md->nf);
        if (gv < md->g_lo) gv = md->g_lo;
        if (gv > md->g_hi) gv = md->g_hi;
    }
    fg[0] = fv;
    fg[1] = gv;
    return (isnan(fv) || isnan(gv)) ? 1 : 0;
}

/* The last equation the observer, the identified system and the control law use into fg[2]: the
 * identified one (model_last), or the exact plant's alpha(x), beta (never undefined: a non-finite
 * value propagates, as in the numpy path, and is reported where it is detected). */
static int model_law(const model_t *md, const double *theta, const double *x, double *fg)
{
    switch (md->kind) {
    case KIND_flexible_joint: fj_law(&md->fj, x, fg); return 0;
    case KIND_dc_motor_arm: dc_law(&md->dc, x, fg); return 0;
    default: return model_last(md, theta, x, fg);
    }
}

/* F_hat(x, u) of the chain model into out[m]; returns 0, or 1 if the networks are undefined */
static int model_F(const model_t *md, const double *x, double u, const double *theta, double *out)
{
    int m = md->m;
    double fg[2];
    for (int i = 0; i < m - 1; ++i) out[i] = md->f[i] + md->g[i] * x[i + 1];
    if (model_law(md, theta, x, fg)) return 1;
    out[m - 1] = fg[0] + fg[1] * u;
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

/* The observer's right-hand side at an RK4 stage (rk4.h): y interpolated linearly over the
 * sub-step, y0 at its start, y0 + c dy at the stage's node c. */
typedef struct {
    const model_t *md;
    const double *theta;
    double y0, dy, u;
    int open_loop;
} observer_stage_t;

static int observer_stage(void *ctx, double c, const double *x, double *dx)
{
    const observer_stage_t *o = ctx;
    return observer_rhs(o->md, x, c == 0.0 ? o->y0 : o->y0 + c * o->dy, o->u, o->theta, dx,
                        o->open_loop);
}

static int observer_advance(const model_t *md, const double *theta, double *xe, double y_prev,
                            double y_now, double u, double T, int nsub, int open_loop)
{
    int n = md->n;
    double dt = T / nsub, dy = (y_now - y_prev) / nsub;
    observer_stage_t o = {md, theta, 0.0, dy, u, open_loop};
    for (int s = 0; s < nsub; ++s) {
        o.y0 = y_prev + s * dy;
        if (nfbc_rk4_step(observer_stage, &o, n, xe, dt)) return 1;
    }
    for (int i = 0; i < n; ++i) if (!isfinite(xe[i])) return 2;
    return 0;
}

/* The identified system's right-hand side F_hat(x, u) with u held (rk4.h). */
typedef struct {
    const model_t *md;
    const double *theta;
    double u;
} model_stage_t;

static int model_stage(void *ctx, double c, const double *x, double *dx)
{
    const model_stage_t *s = ctx;
    (void)c;
    return model_F(s->md, x, s->u, s->theta, dx);
}

static int model_advance(const model_t *md, const double *theta, double *xi, double u, double T,
                         int nsub)
{
    double dt = T / nsub;
    model_stage_t st = {md, theta, u};
    for (int s = 0; s < nsub; ++s)
        if (nfbc_rk4_step(model_stage, &st, md->m, xi, dt)) return 1;
    return 0;
}


/* Observer (12) over one sample: xe[n_xe] in place (open_loop: no output injection, for a missing
 * sample); theta holds n_theta parameters. Returns 0 ok, 1 undefined model, 2 non-finite,
 * 3 refused (descriptor, buffer sizes or nsub out of range; nothing written). */
int nfbc_observer_advance(const nfbc_model *model, const double *theta, int32_t n_theta,
                          double *xe, int32_t n_xe, double y_prev, double y_now, double u,
                          double T, int32_t nsub, int32_t open_loop)
{
    model_t md;
    if (model_view(model, &md) || n_theta != md.nf + md.ng || n_xe != md.n || nsub < 1) return 3;
    return observer_advance(&md, theta, xe, y_prev, y_now, u, T, nsub, open_loop);
}

/* Identified system (4) over one sample: xi[n_xi] in place. Returns 0 ok, 1 undefined model,
 * 3 refused (as above). */
int nfbc_model_advance(const nfbc_model *model, const double *theta, int32_t n_theta, double *xi,
                       int32_t n_xi, double u, double T, int32_t nsub)
{
    model_t md;
    if (model_view(model, &md) || n_theta != md.nf + md.ng || n_xi != md.m || nsub < 1) return 3;
    return model_advance(&md, theta, xi, u, T, nsub);
}

/* fg NaN, then the descriptor viewed into *md and the sizes checked: 0, or 1 (refused) */
static int model_point(const nfbc_model *model, int32_t n_theta, int32_t n_x, model_t *md,
                       double *fg)
{
    fg[0] = fg[1] = NAN;
    return model_view(model, md) || n_theta != md->nf + md->ng || n_x < md->m;
}

/* f_hat and clipped g_hat of the identified last equation at x[n_x >= m] into fg[2] (outputs of
 * the controller, whatever the model's kind); returns 0, 1 undefined, 3 refused (as above; fg
 * NaN). */
int nfbc_model_last(const nfbc_model *model, const double *theta, int32_t n_theta,
                    const double *x, int32_t n_x, double *fg)
{
    model_t md;
    if (model_point(model, n_theta, n_x, &md, fg)) return 3;
    return model_last(&md, theta, x, fg);
}

/* The last equation the observer and the control law use (the identified one, or the exact
 * plant's alpha, beta) at x[n_x >= m] into fg[2]; returns as nfbc_model_last. */
int nfbc_model_law(const nfbc_model *model, const double *theta, int32_t n_theta,
                   const double *x, int32_t n_x, double *fg)
{
    model_t md;
    if (model_point(model, n_theta, n_x, &md, fg)) return 3;
    return model_law(&md, theta, x, fg);
}

/* Why a descriptor is refused, for the error message (kernel.py): 0 accepted; 1 its counts or
 * networks (model_view); 2 its told parameters, *bad the index of the first out of range, or -1
 * when all are in range but a derived quantity is not usable (an inertia, det, beta), -2 a wrong
 * kind or number of parameters. */
int nfbc_model_check(const nfbc_model *model, int32_t *bad)
{
    model_t md;
    fj_t fj;
    dc_t dc;
    int b = -2;
    *bad = -2;
    if (model != NULL && model->kind > KIND_identified && model->kind < KIND_COUNT) {
        if (model->n_plant < 0 || model->n_plant > MAXPL
            || plant_view(model->kind, model->plant, model->n_plant, &fj, &dc, &b)) {
            *bad = b;
            return 2;
        }
    }
    return model_view(model, &md) ? 1 : 0;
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

#ifndef M_PI
#define M_PI 3.14159265358979323846
#endif
#define STEP_OK 0
#define STEP_BAIL 1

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

/* Exported for tests: clip_eigenvalues in place on the n x n P (n <= MAXP) held in n_P doubles;
 * 0, or 1 (refused, or QL did not converge). */
int nfbc_clip_eigenvalues(double *P, int32_t n_P, int32_t n, double pmin, double pmax)
{
    if (n < 1 || n > MAXP || n_P < n * n) return 1;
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

/* Optional per-part timing (prof non-NULL: PROF_COUNT accumulators in us, and the number of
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

/* One ordinary sample: md the model, c the constants, s the state's arrays (each with its
 * length), sc[n_sc] the scalars (NFBC_SCALARS order, in and out), y the measurement, r the
 * square wave; prof NULL or n_prof = PROF_COUNT + 1 accumulators. Returns STEP_OK with the state
 * advanced, or STEP_BAIL with nothing written: the samples it leaves to the numpy path, and any
 * descriptor, count, length or scalar out of range (checked first, against the capacities and the
 * model). */
int nfbc_step(const nfbc_model *model, const nfbc_step_consts *c, const nfbc_state *s, double *sc,
              int32_t n_sc, double y, double r, double *prof, int32_t n_prof)
{
    if (prof != NULL && n_prof != PROF_COUNT + 1) return STEP_BAIL;
    double pr[PROF_COUNT] = {0}, t_mark = prof ? now_us() : 0.0;
    model_t md;
    if (c == NULL || s == NULL || sc == NULL || n_sc != C_COUNT || model_view(model, &md))
        return STEP_BAIL;
    const int m = c->m, n = c->n, N = m + 1, np_ = c->n_params;
    /* every count within the buffers below and consistent with the model */
    if (m != md.m || n != md.n || np_ < 1 || np_ > MAXP || c->nf != md.nf || md.nf + md.ng != np_
        || c->f_identified != md.has_f || c->g_identified != md.has_g
        || c->n_act < 1 || c->n_act > np_ || c->n_ref < 1 || c->n_ref > MAXN
        || c->n_w < 1 || c->n_w > MAXN || c->nsub < 1 || c->n_excite < 0
        || c->n_excite > c->n_excitation || (c->n_excite > 0 && c->excitation == NULL))
        return STEP_BAIL;
    if (c->has_active)
        for (int i = 0; i < c->n_act; ++i)
            if (c->active[i] < 0 || c->active[i] >= np_) return STEP_BAIL;
    /* the scalars within range (and so their conversions to int) */
    if (!(sc[C_k] >= 0.0 && sc[C_k] < 2147483647.0 && sc[C_k_change] >= -1.0
          && sc[C_k_change] < 2147483647.0 && sc[C_id_quiet] >= 0.0
          && sc[C_id_quiet] < 2147483647.0 && (sc[C_phase] == 0.0 || sc[C_phase] == 1.0)
          && sc[C_p_dim] >= 1.0 && sc[C_p_dim] <= MAXP))
        return STEP_BAIL;
    const double T = c->T;
    if (!(sc[C_k] >= 0.0 && sc[C_k] < 2147483647.0 && sc[C_k_change] >= -1.0
          && sc[C_k_change] < 2147483647.0 && sc[C_id_quiet] >= 0.0 && sc[C_id_quiet] < 2147483647.0
          && (sc[C_phase] == 0.0 || sc[C_phase] == 1.0) && sc[C_p_dim] >= 1.0 && sc[C_p_dim] <= MAXP))
        return STEP_BAIL;                    /* scalars out of range (their int conversions too) */
    const int k = (int)sc[C_k], phase = (int)sc[C_phase];
    const int t_idx = k - c->n_comm;
    const int tracking = phase == 1;
    if (k == 0 || t_idx == 0 || (tracking && t_idx < 0) || (!tracking && t_idx > 0)) return STEP_BAIL;
    int k_change = (int)sc[C_k_change];
    if (tracking && k_change >= 0 && k - k_change <= c->n_restart) return STEP_BAIL;
    const int pdim = tracking ? c->n_act : np_;
    if ((int)sc[C_p_dim] != pdim) return STEP_BAIL;
    /* the state's arrays hold what this configuration reads and writes */
    const int nw = c->n_w;
    if (s->n_xe != n || s->n_theta != np_ || s->n_P != pdim * pdim || s->n_wy != N
        || s->n_wu != N || s->n_wr != c->n_ref || s->n_K != m * nw || s->n_mem != m + 1
        || s->n_diag != 4 * m + 1 || s->n_xi != m)
        return STEP_BAIL;

    /* work copies: nothing in S changes unless the step succeeds */
    double xe[MAXN], theta[MAXP], wy[MAXN], wu[MAXN], wr[MAXN], K[MAXN], mem[MAXN + 1];
    double xi[MAXN], diag[4 * MAXN + 1];
    double P[MAXP * MAXP];
    memcpy(xe, s->xe, sizeof(double) * n);
    memcpy(theta, s->theta, sizeof(double) * np_);
    memcpy(P, s->P, sizeof(double) * pdim * pdim);
    memcpy(wy, s->wy, sizeof(double) * N);
    memcpy(wu, s->wu, sizeof(double) * N);
    memcpy(wr, s->wr, sizeof(double) * c->n_ref);
    memcpy(K, s->K + (m - 1) * nw, sizeof(double) * nw);
    memcpy(mem, s->mem, sizeof(double) * (m + 1));
    memcpy(diag, s->diag, sizeof(double) * (4 * m + 1));
    memcpy(xi, s->xi, sizeof(double) * m);
    double y_prev = sc[C_y_prev], u_prev = sc[C_u], id_level = sc[C_id_level];
    int id_quiet = (int)sc[C_id_quiet];
    MARK(PR_COPIES);

    /* 2-3. filters and identification */
    if (c->filter) {
        double tmp[MAXN];
        const double *Phi = c->Phi_y, *G0 = c->G0_y, *G1 = c->G1_y;
        matvec(Phi, wy, N, N, tmp);
        for (int i = 0; i < N; ++i) wy[i] = tmp[i] + G0[i] * y_prev + G1[i] * (y - y_prev);
        Phi = c->Phi_u; G0 = c->G0_u;
        matvec(Phi, wu, N, N, tmp);
        for (int i = 0; i < N; ++i) wu[i] = tmp[i] + G0[i] * u_prev;
        MARK(PR_FILTERS);
        int identifying = c->identify && (tracking ? c->adapt_tracking : k <= c->n_excite);
        if (identifying && id_quiet == 0) {
            double v[MAXN + 2], xs[MAXN + 1], phi[MAXP];
            for (int i = 0; i < N; ++i) v[i] = wy[i];
            v[N] = 1.0;
            matvec(c->C, v, m + 1, m + 2, xs);
            double uf = wu[0], target = xs[m];
            int nf = c->nf;
            if (c->f_identified) {
                if (anfis_regressor(&md.fnet, xs, phi)) return STEP_BAIL;
            } else {
                target -= c->f_known;
            }
            if (c->g_identified) {
                if (anfis_regressor(&md.gnet, xs, phi + nf)) return STEP_BAIL;
                for (int i = nf; i < np_; ++i) phi[i] = phi[i] * uf;
            } else {
                target -= c->g_known * uf;
            }
            MARK(PR_REGRESSION);
            if (tracking && c->detect) {
                double ms = sqrt(1.0 + dot(phi, phi, np_));
                double e = (target - dot(phi, theta, np_)) / ms;
                double level = isfinite(id_level) ? id_level : e * e;
                double bound = c->threshold * sqrt(level) + c->floor;
                double a = c->a_det;
                double ee = e * e, bb = bound * bound;
                id_level = (1.0 - a) * level + a * (ee < bb ? ee : bb);
                if (fabs(e) > bound && (k_change < 0 || k - k_change > c->n_holdoff))
                    return STEP_BAIL;          /* a change: the restart is the Python path's */
            }
            MARK(PR_CHANGE);
            const int *act = (tracking && c->has_active) ? c->active : NULL;
            int rc = rls_update(theta, P, phi, target, np_, act, pdim,
                                tracking ? c->track_lam : c->lam,
                                tracking ? c->track_p_min : c->p_min,
                                tracking ? c->track_p_max : c->p_max,
                                c->has_bounds ? c->lower : NULL,
                                c->has_bounds ? c->upper : NULL,
                                c->normalize, tracking ? c->directional : 0);
            if (rc) return STEP_BAIL;
            MARK(PR_RLS);
        }
    }
    /* 4. observer */
    const double *theta_obs = (tracking || c->obs_model_comm) ? theta : c->theta_prior;
    if (observer_advance(&md, theta_obs, xe, y_prev, y, u_prev, T,
                              c->nsub, 0))
        return STEP_BAIL;
    if (id_quiet > 0) id_quiet -= 1;
    MARK(PR_OBSERVER);
    if (tracking) {
        int finite = 1;
        for (int i = 0; i < m; ++i) finite &= isfinite(xi[i]);
        if (finite) {
            double xn[MAXN];
            memcpy(xn, xi, sizeof(double) * m);
            int rc = model_advance(&md, theta, xn, u_prev, T, c->nsub);
            int ok = rc == 0;
            for (int i = 0; i < m; ++i) ok &= fabs(xn[i]) < 1e6;
            for (int i = 0; i < m; ++i) xi[i] = ok ? xn[i] : NAN;
        }
    }
    MARK(PR_IDSYS);
    /* 5-6. reference and control: fg the identified last equation (diagnostics), fl the law's
     * (the same, or the exact plant's) */
    double fg[2], fl[2];
    int undefined = model_last(&md, theta, xe, fg);
    if (md.kind == KIND_identified) {
        fl[0] = fg[0];
        fl[1] = fg[1];
    } else {
        model_law(&md, theta, xe, fl);
    }
    double u;
    double Knew[MAXN];
    memcpy(Knew, K, sizeof(double) * nw);
    if (t_idx < 0) {
        u = k < c->n_excite ? c->excitation[k] : 0.0;
    } else {
        if (undefined) return STEP_BAIL;
        const int nr = c->n_ref;
        const double *ra = c->ref_a;
        double jet[2 * MAXN + 2], yd[MAXN + 1];
        int nj = 0;
        for (int i = 0; i < nr; ++i) jet[nj++] = wr[i];
        jet[nj] = c->ref_gain * r - dot(ra, wr, nr);
        nj++;
        while (nj < m + 1) {
            jet[nj] = -dot(ra, jet + nj - nr, nr);
            nj++;
        }
        for (int i = 0; i <= m; ++i) yd[i] = jet[i];
        double tmp[MAXN];
        matvec(c->ref_Phi, wr, nr, nr, tmp);
        for (int i = 0; i < nr; ++i) wr[i] = tmp[i] + c->ref_Gam[i] * r;
        double sigma_comp = c->extended ? c->sigma_gain * xe[m] : 0.0;
        const int nv = 2 * m + 2;
        double v[2 * MAXN + 2], z[MAXN], xd[MAXN];
        for (int i = 0; i < m; ++i) v[i] = xe[i];
        for (int i = 0; i <= m; ++i) v[m + i] = yd[i];
        v[nv - 1] = 1.0;
        matvec(c->form_z, v, m, nv, z);
        matvec(c->form_xd, v, m, nv, xd);
        double num = dot(c->form_num, v, nv) - fl[0] - sigma_comp;
        if (c->vsc) {
            const double *wc = c->w_const;
            double phi[MAXN], zm = z[m - 1];
            double s = (2.0 / M_PI) * atan(zm / c->mu);
            for (int j = 0; j < nw; ++j) phi[j] = s * wc[j];
            num -= dot(Knew, phi, nw);
            double scale = (1.0 * T) * c->Gamma;
            for (int j = 0; j < nw; ++j) {
                Knew[j] += scale * (phi[j] * zm - c->sigma * Knew[j]);
                if (Knew[j] < c->K_min) Knew[j] = c->K_min;
                if (Knew[j] > c->K_max) Knew[j] = c->K_max;
            }
        }
        double g = fl[1], gmin = c->g_min;
        if (gmin > 0.0 && fabs(g) < gmin) g = g >= 0 ? gmin : -gmin;
        if (g == 0.0) return STEP_BAIL;
        u = num / g;
        for (int i = 0; i < m; ++i) mem[i] = xd[i];
        mem[m] = u;
        if (fabs(u) > c->u_max) memcpy(Knew, K, sizeof(double) * nw);   /* anti-windup */
        diag[0] = yd[0];
        for (int i = 0; i < m; ++i) { diag[1 + i] = z[i]; diag[1 + m + i] = xd[i]; }
    }
    if (isfinite(c->u_max)) {
        double umax = c->u_max;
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
    memcpy(s->xe, xe, sizeof(double) * n);
    memcpy(s->theta, theta, sizeof(double) * np_);
    memcpy(s->P, P, sizeof(double) * pdim * pdim);
    memcpy(s->wy, wy, sizeof(double) * N);
    memcpy(s->wu, wu, sizeof(double) * N);
    memcpy(s->wr, wr, sizeof(double) * c->n_ref);
    memcpy(s->K + (m - 1) * nw, Knew, sizeof(double) * nw);
    memcpy(s->mem, mem, sizeof(double) * (m + 1));
    memcpy(s->diag, diag, sizeof(double) * (4 * m + 1));
    memcpy(s->xi, xi, sizeof(double) * m);
    sc[C_u] = u;
    sc[C_id_level] = id_level;
    sc[C_id_quiet] = id_quiet;
    MARK(PR_COPIES);
    if (prof) {
        for (int i = 0; i < PROF_COUNT; ++i) prof[i] += pr[i];
        prof[PROF_COUNT] += 1.0;
    }
    return STEP_OK;
}
