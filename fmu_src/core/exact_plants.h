/* The plants' exact normal forms, for the exact-model baseline of the controller's kernel
 * (fmu_src/core/_kernel.c, which includes this header once and declares the descriptor that holds
 * a model's kind and told parameters). Header only, like rk4.h; needs <math.h>.
 *
 * Each plant: its told parameters, declared once by an X-macro list (names, order and rules of
 * plant_model's parameter classes, which the kernel exports in its layout tables), the constants
 * derived from them (*_view, refusing what is not usable), and the last normal-form equation
 * zeta_m' = alpha(zeta) + beta u at a state (*_law). */
#ifndef NFBC_EXACT_PLANTS_H
#define NFBC_EXACT_PLANTS_H

/* The exact models' kinds X(name, order) (their ids are their positions), and each plant's told
 * parameters X(name, rule): rule 1 must be > 0, 0 must be >= 0 (every one finite); the names and
 * rules of plant_model's FlexibleJointParams (Table 1) and DcMotorArmParams. */
#define NFBC_MODEL_KINDS(X) X(identified, 0) X(flexible_joint, 4) X(dc_motor_arm, 3)
#define NFBC_FLEXIBLE_JOINT_PARAMS(X) \
    X(a, 1) X(b, 0) X(J_m, 1) X(J_s, 1) X(J_l, 1) X(J_p, 0) X(m_l, 1) X(m_p, 0) X(k, 1) X(d, 0) \
    X(c_m, 0) X(c_l, 0) X(r, 1) X(g, 0)
#define NFBC_DC_MOTOR_ARM_PARAMS(X) X(J, 1) X(b, 0) X(K, 1) X(R, 1) X(L, 1) X(m, 0) X(l, 0) X(g, 0)

#define KIND_INDEX(name, order) KIND_##name,
enum { NFBC_MODEL_KINDS(KIND_INDEX) KIND_COUNT };
#define FJ_INDEX(name, rule) FJ_##name,
enum { NFBC_FLEXIBLE_JOINT_PARAMS(FJ_INDEX) FJ_COUNT };
#define DC_INDEX(name, rule) DC_##name,
enum { NFBC_DC_MOTOR_ARM_PARAMS(DC_INDEX) DC_COUNT };

/* The last normal-form equation zeta_m' = alpha(zeta) + beta u of a plant told its parameters:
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

#endif
