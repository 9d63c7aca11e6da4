/*
 * Compiled step of estimators.bank.FilterBank: advances k selected instances by one sample each,
 * in place on the bank's own numpy state arrays (loaded with ctypes, not imported), and
 * bodycap_bank_run: T such steps in one call, for whole recordings (no Python per sample).
 *
 * It is one of the filter's two copies: it implements the arithmetic of the scalar reference
 * TwoStageEKF.update (estimators/ekf.py, which documents it and is the bank's fallback where this
 * library is not built), one instance at a time, with rewrites that change only the rounding:
 * range checks on squared norms, series for the small rotations, normalisation of near-unit
 * quaternions without a square root, and the covariance kept on its upper triangle.  The tests
 * hold the two to 1e-9.
 * The state layout and the constants are defined in estimators/common.py; the tables below
 * repeat them and tests/estimators/test_layout.py holds them equal.  Per-instance parameters
 * come as arrays of length n (the Python side broadcasts scalars once).
 *
 * It must never: allocate, keep state between calls, use anything beyond <math.h>, <stdint.h>
 * and <stddef.h>, touch an instance outside the given index list, or call the Python C API
 * (it is loaded with ctypes.CDLL, which releases the GIL during a call).  A call with an index out of
 * range (negative included) or listed twice changes nothing and returns an error code (the
 * Python side then counts negative indices from the end, or refuses the call).
 *
 * When the state layout or the signature changes, bump BODYCAP_KERNEL_ABI (and the Python side).
 *
 * Longer than 600 lines for one job: it is one translation unit on purpose — the step and its
 * small helpers are compiled together so they inline, and setup.py builds one file per library.
 */
#include <math.h>
#include <stddef.h>
#include <stdint.h>

#define BODYCAP_KERNEL_ABI 6

/* estimators/frames.py and estimators/common.py constants */
#define GRAVITY 9.81
#define ACC_RANGE (16.0 * 9.81)
#define GYR_RANGE 35.0
#define MAX_DT 1.0
#define MIN_DT 1e-6
#define NOMINAL_DT 0.01
#define INIT_TILT_SIGMA 0.05
#define INIT_HEADING_SIGMA_MAG 0.1
#define INIT_HEADING_SIGMA_NOMAG 3.141592653589793
#define CALM_AT_START 1e9
#define PI_ 3.141592653589793
#define SQRT2_ 1.4142135623730951

/* order of the state pointers (matched by name to estimators/common.py STATE_FIELDS) */
enum {
    S_Q, S_BIAS, S_P, S_INITIALIZED, S_GYR_LP, S_ACC_LP, S_ACC_EARTH_LP, S_REST_T,
    S_MAG_REF, S_MAG_REF_OK, S_MAG_CAND, S_MAG_CAND_T, S_MAG_CAND_OK, S_MAG_CALM_T, S_SKIPPED,
    S_MAG_SKIPPED, S_FUSED, S_AT_REST, S_ACC_REJECTED, S_MAG_DISTURBED, S_HEADING_AGE, S_HEADING_SEEN, S_COUNT
};

/* order of the parameter pointers (matched by name to estimators/common.py FLOAT_PARAMS) */
enum {
    P_GYR_NOISE, P_BIAS_WALK, P_BIAS_SIGMA0, P_ACC_NOISE, P_ACC_ADAPT, P_ACC_REJECT, P_MAG_NOISE,
    P_MAG_NORM_TOL, P_ACC_TAU, P_MAG_DIP_TOL, P_MAG_ADAPT, P_MAG_REJECT, P_MAG_REF_TAU,
    P_MAG_NEW_FIELD_S, P_MAG_NEW_MIN_GYR, P_MAG_SETTLE_S, P_REST_GYR, P_REST_GYR_MAX, P_REST_ACC, P_REST_TIME,
    P_REST_LP_TAU, P_REST_BIAS_NOISE, P_OUTPUT_LEAD, P_COUNT
};

#ifndef BODYCAP_KERNEL_SRC_SHA
#define BODYCAP_KERNEL_SRC_SHA "unknown"
#endif

int bodycap_kernel_abi(void) { return BODYCAP_KERNEL_ABI; }

/* sha256 of this file at build time (setup.py), so a stale build is noticed and not used */
const char *bodycap_kernel_source_sha(void) { return BODYCAP_KERNEL_SRC_SHA; }

/* names of the state and parameter pointers, in the order of the enums above */
const char *bodycap_kernel_layout(void)
{
    return "q,bias,P,initialized,gyr_lp,acc_lp,acc_earth_lp,rest_t,mag_ref,mag_ref_ok,mag_cand,"
           "mag_cand_t,mag_cand_ok,mag_calm_t,skipped,mag_skipped,fused,at_rest,acc_rejected,mag_disturbed,"
           "heading_age,heading_seen;"
           "gyr_noise,bias_walk,bias_sigma0,acc_noise,acc_adapt,acc_reject,mag_noise,mag_norm_tol,acc_tau,"
           "mag_dip_tol,mag_adapt,mag_reject,mag_ref_tau,mag_new_field_s,mag_new_min_gyr,mag_settle_s,rest_gyr,"
           "rest_gyr_max,rest_acc,rest_time,rest_lp_tau,rest_bias_noise,output_lead";
}

/* ------------------------------------------------------------------ helpers (numpy semantics) */

/* the step's small helpers are inlined: calls cost more than most of them compute */
#if defined(__GNUC__) || defined(__clang__)
#define HOT static inline __attribute__((always_inline))
#else
#define HOT static inline
#endif

HOT double sumsq3(const double *v) { return ((0.0 + v[0] * v[0]) + v[1] * v[1]) + v[2] * v[2]; }
HOT double norm3(const double *v) { return sqrt(sumsq3(v)); }

/* ‖v‖ < t without the square root (t > 0, or nothing is below it; NaN compares false) */
HOT int norm_below(const double *v, double t) { return t > 0.0 && sumsq3(v) < t * t; }

static double np_minimum(double a, double b) { return (isnan(a) || isnan(b)) ? NAN : (a < b ? a : b); }
static double np_maximum(double a, double b) { return (isnan(a) || isnan(b)) ? NAN : (a > b ? a : b); }

HOT void cross(const double *a, const double *b, double *out)
{
    double c0 = a[1] * b[2] - a[2] * b[1];
    double c1 = a[2] * b[0] - a[0] * b[2];
    double c2 = a[0] * b[1] - a[1] * b[0];
    out[0] = c0;
    out[1] = c1;
    out[2] = c2;
}

/* quaternion.multiply: out = p ⊗ q (out may alias) */
HOT void qmul(const double *p, const double *q, double *out)
{
    double pw = p[0], px = p[1], py = p[2], pz = p[3];
    double qw = q[0], qx = q[1], qy = q[2], qz = q[3];
    out[0] = pw * qw - px * qx - py * qy - pz * qz;
    out[1] = pw * qx + px * qw + py * qz - pz * qy;
    out[2] = pw * qy - px * qz + py * qw + pz * qx;
    out[3] = pw * qz + px * qy - py * qx + pz * qw;
}

/* quaternion.normalize, in place */
HOT void qnormalize(double *q)
{
    double n2 = (((0.0 + q[0] * q[0]) + q[1] * q[1]) + q[2] * q[2]) + q[3] * q[3];
    if (fabs(n2 - 1.0) < 1e-8) {
        /* a unit quaternion after one small rotation: 1/√n² = (3 − n²)/2 to within 3/8·(n²−1)²
         * < 4e-17, below rounding, without the square root and the division */
        double inv = 0.5 * (3.0 - n2);
        q[0] *= inv;
        q[1] *= inv;
        q[2] *= inv;
        q[3] *= inv;
        return;
    }
    double n = sqrt(n2);
    if (!isfinite(n) || n < 1e-12) {
        q[0] = 1.0;
        q[1] = q[2] = q[3] = 0.0;
    } else { /* one division (quaternion.normalize divides each component: the same to rounding) */
        double inv = 1.0 / n;
        q[0] *= inv;
        q[1] *= inv;
        q[2] *= inv;
        q[3] *= inv;
    }
}

/* quaternion.rotate: out = q ⊗ v ⊗ q* (out may alias v) */
HOT void qrotate(const double *q, const double *v, double *out)
{
    double w = q[0];
    const double *u = q + 1;
    double t[3], ut[3];
    cross(u, v, t);
    t[0] *= 2.0;
    t[1] *= 2.0;
    t[2] *= 2.0;
    cross(u, t, ut);
    out[0] = v[0] + w * t[0] + ut[0];
    out[1] = v[1] + w * t[1] + ut[1];
    out[2] = v[2] + w * t[2] + ut[2];
}

/*
 * quaternion.exp_map of a rotation vector.  The rotations of one sample are small: below half an
 * angle h of 0.1 rad, cos(h) and sin(h)/(2h) come from their Taylor series, to the h⁶ term below
 * h = 0.01 and to the h¹⁰ term above (truncation below 3e-21, i.e. libm's results to rounding),
 * at a fraction of libm's cost and without a square root.
 */
HOT void qexp(const double *v, double *out)
{
    double t2 = sumsq3(v);
    double k, c;
    if (t2 < 4e-4) { /* h < 0.01: a filter correction, most rotations of one sample */
        double h2 = 0.25 * t2;
        c = 1.0 + h2 * (-1.0 / 2.0 + h2 * (1.0 / 24.0 + h2 * (-1.0 / 720.0)));
        k = 0.5 * (1.0 + h2 * (-1.0 / 6.0 + h2 * (1.0 / 120.0 + h2 * (-1.0 / 5040.0))));
    } else if (t2 < 0.04) { /* h < 0.1, decided on the square */
        double h2 = 0.25 * t2;
        c = 1.0 + h2 * (-1.0 / 2.0 + h2 * (1.0 / 24.0 + h2 * (-1.0 / 720.0 + h2 * (1.0 / 40320.0 + h2 * (-1.0 / 3628800.0)))));
        k = 0.5 * (1.0 + h2 * (-1.0 / 6.0 + h2 * (1.0 / 120.0 + h2 * (-1.0 / 5040.0 + h2 * (1.0 / 362880.0 + h2 * (-1.0 / 39916800.0))))));
    } else {
        double theta = sqrt(t2), half = 0.5 * theta;
        k = sin(half) / theta;
        c = cos(half);
    }
    out[0] = c;
    out[1] = k * v[0];
    out[2] = k * v[1];
    out[3] = k * v[2];
}

/* quaternion.to_matrix */
HOT void qmatrix(const double *q, double r[3][3])
{
    double w = q[0], x = q[1], y = q[2], z = q[3];
    r[0][0] = w * w + x * x - y * y - z * z;
    r[0][1] = 2.0 * (x * y - w * z);
    r[0][2] = 2.0 * (x * z + w * y);
    r[1][0] = 2.0 * (x * y + w * z);
    r[1][1] = w * w - x * x + y * y - z * z;
    r[1][2] = 2.0 * (y * z - w * x);
    r[2][0] = 2.0 * (x * z - w * y);
    r[2][1] = 2.0 * (y * z + w * x);
    r[2][2] = w * w - x * x - y * y + z * z;
}

/* common.butter2: (b0, b1, b2, a1, a2) */
static void butter2(double tau, double dt, double c[5])
{
    if (tau <= 0.0) {
        c[0] = 1.0;
        c[1] = c[2] = c[3] = c[4] = 0.0;
        return;
    }
    double fc = SQRT2_ / (2.0 * PI_ * tau);
    double k = tan(PI_ * np_minimum(fc * dt, 0.45));
    double norm = 1.0 / (1.0 + SQRT2_ * k + k * k);
    double b0 = k * k * norm;
    c[0] = b0;
    c[1] = 2.0 * b0;
    c[2] = b0;
    c[3] = 2.0 * (k * k - 1.0) * norm;
    c[4] = (1.0 - SQRT2_ * k + k * k) * norm;
}

/* quaternion.from_two_vectors(a, b) */
static void from_two_vectors(const double *a_in, const double *b_in, double *q)
{
    double na = norm3(a_in), nb = norm3(b_in);
    double a[3] = {a_in[0] / na, a_in[1] / na, a_in[2] / na};
    double b[3] = {b_in[0] / nb, b_in[1] / nb, b_in[2] / nb};
    double c[3];
    cross(a, b, c);
    double d = ((0.0 + a[0] * b[0]) + a[1] * b[1]) + a[2] * b[2];
    if (1.0 + d < 1e-6) { /* (nearly) antiparallel: π about an axis orthogonal to a, then −a onto b */
        static const double ex[3] = {1.0, 0.0, 0.0}, ey[3] = {0.0, 1.0, 0.0};
        double o[3], na_[3] = {-a[0], -a[1], -a[2]}, cr[3], flip[4], rest[4];
        cross(a, ex, o);
        if (norm3(o) < 1e-3)
            cross(a, ey, o);
        flip[0] = 0.0;
        flip[1] = o[0];
        flip[2] = o[1];
        flip[3] = o[2];
        qnormalize(flip);
        cross(na_, b, cr);
        rest[0] = 1.0 - d;
        rest[1] = cr[0];
        rest[2] = cr[1];
        rest[3] = cr[2];
        qnormalize(rest);
        qmul(rest, flip, q);
    } else {
        q[0] = 1.0 + d;
        q[1] = c[0];
        q[2] = c[1];
        q[3] = c[2];
    }
    qnormalize(q);
}

/* common.initial_orientation for one row; mag NULL = no valid magnetometer sample */
static int initial_orientation(const double *acc, const double *mag, double *q)
{
    static const double ez[3] = {0.0, 0.0, 1.0};
    double an = norm3(acc);
    double up[3] = {acc[0] / an, acc[1] / an, acc[2] / an};
    double q_tilt[4];
    from_two_vectors(up, ez, q_tilt);
    double m_e[3] = {0.0, 0.0, 0.0};
    int ok = 0;
    if (mag != NULL) {
        qrotate(q_tilt, mag, m_e);
        ok = isfinite(mag[0]) && isfinite(mag[1]) && isfinite(mag[2]) && hypot(m_e[0], m_e[1]) > 1e-9;
    }
    double psi = ok ? atan2(m_e[0], m_e[1]) : 0.0;
    double half = 0.5 * psi;
    double s = sin(half);
    double q_yaw[4] = {cos(half), s * 0.0, s * 0.0, s * 1.0};
    qmul(q_yaw, q_tilt, q);
    qnormalize(q);
    return ok;
}

/*
 * ekf._scalar_update: the Joseph-form update with the gain's rows masked by keep (entries 0 or 1),
 * in its closed form P'_ac = P_ac − P_ai P_ci / S (unchanged where keep_a = keep_c = 0), for an
 * instance that takes the measurement; one that does not take it is left untouched.  The step
 * keeps P symmetric by construction and works on its upper triangle (r ≤ c) only: this reads and
 * writes nothing else.
 */
HOT void scalar_update(double P[6][6], double *delta, int i, double sign, double innovation, double r,
                       const double *keep)
{
    double Pi[6], v[6];
    int a, c;
    for (a = 0; a < 6; a++)
        Pi[a] = a <= i ? P[a][i] : P[i][a];
    double S = Pi[i] + r;
    double inv = 1.0 / S;
    double g = sign * inv;
    double nu = innovation - sign * delta[i];
    for (a = 0; a < 6; a++) {
        delta[a] += ((g * Pi[a]) * keep[a]) * nu;
        v[a] = Pi[a] * inv;
    }
    for (a = 0; a < 6; a++)
        for (c = a; c < 6; c++)
            if (keep[a] != 0.0 || keep[c] != 0.0)
                P[a][c] = P[a][c] - v[a] * Pi[c];
}

/* apply an error-state correction: q ← normalize(exp(δθ) ⊗ q), low-pass states follow, b += δb */
HOT void apply_correction(const double *delta, double *q, double *z, double *b)
{
    double rot[4];
    if (delta[0] == 0.0 && delta[1] == 0.0 && delta[2] == 0.0 && delta[3] == 0.0 && delta[4] == 0.0 &&
        delta[5] == 0.0) { /* exp(0) ⊗ q is q and the low-pass states stay, bit for bit: only normalise */
        qnormalize(q);
        return;
    }
    qexp(delta, rot);
    qmul(rot, q, q);
    qnormalize(q);
    qrotate(rot, z, z);
    qrotate(rot, z + 3, z + 3);
    b[0] = b[0] + delta[3];
    b[1] = b[1] + delta[4];
    b[2] = b[2] + delta[5];
}

#define PRM(name) (prm[name][i])

/* ---------------------------------------------------------------------------- the step */
/*
 * n: bank size; k: number of samples; idx: (k,) instance indices; gyr, acc: (k,3);
 * mag: (k,3) or NULL (absent); dt: (k,) or NULL (dt_default for all); dt_init: 1/rate_hz
 * (the initial low-pass); estimate_bias: Params.estimate_bias; state: S_COUNT pointers;
 * prm: P_COUNT pointers to arrays of length n; mark: n zero bytes (scratch, left zero);
 * q_out: (k,4) receives the instances' quaternions after the step.
 * Returns 0, -1 (index out of range) or -2 (index listed twice); on error nothing changed.
 */
static int bank_step(int64_t n, int64_t k, const int64_t *idx, const double *gyr, const double *acc,
                     const double *mag, const double *dt_arr, double dt_default, double dt_init, int estimate_bias,
                     void *const *state, const double *const *prm, uint8_t *mark, double *q_out, double *memo);

int bodycap_bank_step(int64_t n, int64_t k, const int64_t *idx, const double *gyr, const double *acc,
                      const double *mag, const double *dt_arr, double dt_default, double dt_init,
                      int estimate_bias, void *const *state, const double *const *prm, uint8_t *mark,
                      double *q_out)
{
    double memo[7] = {NAN, NAN, 0.0, 0.0, 0.0, 0.0, 0.0};
    return bank_step(n, k, idx, gyr, acc, mag, dt_arr, dt_default, dt_init, estimate_bias, state, prm, mark, q_out,
                     memo);
}

/* the step; memo: (acc_tau, dt, b0, b1, b2, a1, a2) of the last butter2, kept across the rows of a run */
static int bank_step(int64_t n, int64_t k, const int64_t *idx, const double *gyr, const double *acc,
                     const double *mag, const double *dt_arr, double dt_default, double dt_init, int estimate_bias,
                     void *const *state, const double *const *prm, uint8_t *mark, double *q_out, double *memo)
{
    double *s_q = (double *)state[S_Q];
    double *s_bias = (double *)state[S_BIAS];
    double *s_P = (double *)state[S_P];
    uint8_t *s_init = (uint8_t *)state[S_INITIALIZED];
    double *s_gyr_lp = (double *)state[S_GYR_LP];
    double *s_acc_lp = (double *)state[S_ACC_LP];
    double *s_z = (double *)state[S_ACC_EARTH_LP];
    double *s_rest_t = (double *)state[S_REST_T];
    double *s_ref = (double *)state[S_MAG_REF];
    uint8_t *s_ref_ok = (uint8_t *)state[S_MAG_REF_OK];
    double *s_cand = (double *)state[S_MAG_CAND];
    double *s_cand_t = (double *)state[S_MAG_CAND_T];
    uint8_t *s_cand_ok = (uint8_t *)state[S_MAG_CAND_OK];
    double *s_calm_t = (double *)state[S_MAG_CALM_T];
    int64_t *s_skipped = (int64_t *)state[S_SKIPPED];
    int64_t *s_mag_skipped = (int64_t *)state[S_MAG_SKIPPED];
    int64_t *s_fused = (int64_t *)state[S_FUSED];
    uint8_t *s_at_rest = (uint8_t *)state[S_AT_REST];
    uint8_t *s_acc_rej = (uint8_t *)state[S_ACC_REJECTED];
    uint8_t *s_mag_dist = (uint8_t *)state[S_MAG_DISTURBED];
    double *s_heading_age = (double *)state[S_HEADING_AGE];
    uint8_t *s_heading_seen = (uint8_t *)state[S_HEADING_SEEN];
    const double bias_keep = estimate_bias ? 1.0 : 0.0;
    const double keep1[6] = {1.0, 1.0, 0.0, bias_keep, bias_keep, bias_keep};
    const double keep2[6] = {0.0, 0.0, 1.0, bias_keep, bias_keep, bias_keep};
    const double keep_all[6] = {1.0, 1.0, 1.0, 1.0, 1.0, 1.0};
    int64_t j;
    int rc = 0;

    /* every index in range and listed once, before anything changes */
    for (j = 0; j < k; j++) {
        int64_t i = idx[j];
        if (i < 0 || i >= n) {
            rc = -1;
            break;
        }
        if (mark[i]) {
            rc = -2;
            break;
        }
        mark[i] = 1;
    }
    for (int64_t u = 0; u < j && u < k; u++)
        mark[idx[u]] = 0;
    if (rc)
        return rc;

    for (j = 0; j < k; j++) {
        const int64_t i = idx[j];
        const double *g = gyr + 3 * j;
        const double *a = acc + 3 * j;
        const double *m = mag ? mag + 3 * j : NULL;
        const double dt = dt_arr ? dt_arr[j] : dt_default;
        double *q = s_q + 4 * i;
        double *b = s_bias + 3 * i;
        double *z = s_z + 6 * i; /* z1 (3), z2 (3) */

        /* validity and skip counting (FilterBank.step) */
        /* the range checks on squared norms (‖v‖ ≤ t ⇔ ‖v‖² ≤ t², no square root) */
        double gs = sumsq3(g), as = sumsq3(a);
        int valid = isfinite(gs) && isfinite(as) && isfinite(dt) && gs <= GYR_RANGE * GYR_RANGE &&
                    as <= ACC_RANGE * ACC_RANGE && as > 1e-12 && dt >= MIN_DT && dt <= MAX_DT;
        double mn = m ? norm3(m) : NAN;
        int mag_ok = valid && isfinite(mn) && mn > 1e-6;
        if (!valid) {
            s_skipped[i] += 1;
        } else {
            int given = m && !(isnan(m[0]) && isnan(m[1]) && isnan(m[2]));
            if (given && !mag_ok)
                s_mag_skipped[i] += 1;
        }
        if (!valid)
            goto out;

        if (!s_init[i]) {
            /* FilterBank._initialize */
            int has_heading = initial_orientation(a, mag_ok ? m : NULL, q);
            double *Pm = s_P + 36 * i;
            int r;
            b[0] = b[1] = b[2] = 0.0;
            for (r = 0; r < 36; r++)
                Pm[r] = 0.0;
            Pm[0] = Pm[7] = INIT_TILT_SIGMA * INIT_TILT_SIGMA;
            Pm[14] = has_heading ? INIT_HEADING_SIGMA_MAG * INIT_HEADING_SIGMA_MAG
                                 : INIT_HEADING_SIGMA_NOMAG * INIT_HEADING_SIGMA_NOMAG;
            {
                double b0s = PRM(P_BIAS_SIGMA0);
                Pm[21] = Pm[28] = Pm[35] = b0s * b0s;
            }
            s_init[i] = 1;
            for (r = 0; r < 3; r++) {
                s_gyr_lp[3 * i + r] = 0.0;
                s_acc_lp[3 * i + r] = a[r];
            }
            {
                double c[5], x0[3];
                butter2(PRM(P_ACC_TAU), dt_init, c);
                qrotate(q, a, x0);
                for (r = 0; r < 3; r++) {
                    z[r] = (1.0 - c[0]) * x0[r];
                    z[3 + r] = (c[2] - c[4]) * x0[r];
                }
            }
            s_calm_t[i] = CALM_AT_START;
            s_heading_age[i] = 0.0;
            s_heading_seen[i] = (uint8_t)has_heading;
            s_fused[i] += 1;
            goto out;
        }

        {
            /* TwoStageEKF._update */
            const double scale_proc = dt / NOMINAL_DT;
            const double scale_meas = NOMINAL_DT / dt;
            double P[6][6];
            int r, c;

            /* rest detector */
            double alpha = dt / (PRM(P_REST_LP_TAU) + dt);
            double gyr_lp[3], acc_lp[3], dg[3], da[3];
            for (r = 0; r < 3; r++) {
                gyr_lp[r] = s_gyr_lp[3 * i + r] + alpha * (g[r] - s_gyr_lp[3 * i + r]);
                acc_lp[r] = s_acc_lp[3 * i + r] + alpha * (a[r] - s_acc_lp[3 * i + r]);
                dg[r] = g[r] - gyr_lp[r];
                da[r] = a[r] - acc_lp[r];
            }
            int still = norm_below(dg, PRM(P_REST_GYR)) && norm_below(gyr_lp, PRM(P_REST_GYR_MAX)) &&
                        norm_below(da, PRM(P_REST_ACC));
            double rest_t = still ? s_rest_t[i] + dt : 0.0;
            int at_rest = rest_t >= PRM(P_REST_TIME);

            /* time update: q ← q ⊗ exp((ω − δ)Δt), P ← F P Fᵀ + Q */
            double R[3][3], G[3][3], GC[3][3], A[3][3], B[3][3], C[3][3];
            qmatrix(q, R);
            {
                double v[3] = {(g[0] - b[0]) * dt, (g[1] - b[1]) * dt, (g[2] - b[2]) * dt};
                double e[4];
                qexp(v, e);
                qmul(q, e, q);
            }
            {
                const double *Ps = s_P + 36 * i;
                for (r = 0; r < 3; r++)
                    for (c = 0; c < 3; c++) {
                        G[r][c] = -R[r][c] * dt;
                        A[r][c] = Ps[6 * r + c];
                        B[r][c] = Ps[6 * r + 3 + c];
                        C[r][c] = Ps[6 * (3 + r) + 3 + c];
                    }
            }
            for (r = 0; r < 3; r++)
                for (c = 0; c < 3; c++)
                    GC[r][c] = G[r][0] * C[0][c] + G[r][1] * C[1][c] + G[r][2] * C[2][c];
            {
                double qa = PRM(P_GYR_NOISE) * PRM(P_GYR_NOISE) * scale_proc;
                double qb = estimate_bias ? PRM(P_BIAS_WALK) * PRM(P_BIAS_WALK) * scale_proc : 0.0 * scale_proc;
                /* the upper triangle only (P is symmetric; scalar_update reads no other entry) */
                for (r = 0; r < 3; r++)
                    for (c = 0; c < 3; c++) {
                        P[r][3 + c] = B[r][c] + GC[r][c];
                        if (c < r)
                            continue;
                        double gbt = G[r][0] * B[c][0] + G[r][1] * B[c][1] + G[r][2] * B[c][2];
                        double bgt = B[r][0] * G[c][0] + B[r][1] * G[c][1] + B[r][2] * G[c][2];
                        double gcgt = GC[r][0] * G[c][0] + GC[r][1] * G[c][1] + GC[r][2] * G[c][2];
                        double eye = r == c ? 1.0 : 0.0;
                        P[r][c] = (((A[r][c] + gbt) + bgt) + gcgt) + qa * eye;
                        P[3 + r][3 + c] = C[r][c] + qb * eye;
                    }
            }

            /* stage 1: accelerometer on the earth-frame 2nd-order Butterworth low-pass, tilt only */
            double x[3], y[3], ze[6], delta[6];
            const double *cf = memo + 2;
            if (!(PRM(P_ACC_TAU) == memo[0] && dt == memo[1])) { /* same tuning and dt as before: same coefficients */
                memo[0] = PRM(P_ACC_TAU);
                memo[1] = dt;
                butter2(memo[0], memo[1], memo + 2);
            }
            qrotate(q, a, x);
            for (r = 0; r < 3; r++) {
                y[r] = cf[0] * x[r] + z[r];
                ze[r] = cf[1] * x[r] - cf[3] * y[r] + z[3 + r];
                ze[3 + r] = cf[2] * x[r] - cf[4] * y[r];
            }
            double ny = norm3(y);
            double up0 = y[0] / ny, up1 = y[1] / ny;
            double dev = fabs(ny - GRAVITY);
            double r1 = (PRM(P_ACC_NOISE) * PRM(P_ACC_NOISE) + PRM(P_ACC_ADAPT) * dev) * scale_meas;
            int use_acc = dev <= PRM(P_ACC_REJECT);
            for (r = 0; r < 6; r++)
                delta[r] = 0.0;
            if (use_acc) {
                scalar_update(P, delta, 1, -1.0, up0, r1, keep1);
                scalar_update(P, delta, 0, 1.0, up1, r1, keep1);
            }
            apply_correction(delta, q, ze, b);

            /* stage 2: magnetometer, heading only, reference / candidate / calm logic */
            double m_e[3] = {0.0, 0.0, 0.0}, dip = 0.0, d2 = 0.0;
            double ref[2] = {s_ref[2 * i], s_ref[2 * i + 1]};
            int ref_ok = s_ref_ok[i];
            double cand[2] = {s_cand[2 * i], s_cand[2 * i + 1]};
            double cand_t = s_cand_t[i];
            double calm_t = s_calm_t[i];
            int calm = 0, disturbed = 0, use_mag = 0, accept = 0, same = 0;
            if (mag_ok) {
                qrotate(q, m, m_e);
                /* hypot(m_e,x, m_e,y) > 1e-6·max(‖m‖, 1e-12), squared (‖m‖ is finite here, so are the squares) */
                double floor_ = 1e-6 * np_maximum(mn, 1e-12);
                mag_ok = m_e[0] * m_e[0] + m_e[1] * m_e[1] > floor_ * floor_;
            }
            if (mag_ok) {
                double sn = m_e[2] / mn;
                dip = asin(sn < -1.0 ? -1.0 : (sn > 1.0 ? 1.0 : sn));
                if (!ref_ok) {
                    ref[0] = mn;
                    ref[1] = dip;
                    ref_ok = 1;
                }
                double ref_norm = np_maximum(ref[0], 1e-9);
                double e1 = (mn - ref[0]) / (ref_norm * PRM(P_MAG_NORM_TOL));
                double e2 = (dip - ref[1]) / PRM(P_MAG_DIP_TOL);
                d2 = e1 * e1 + e2 * e2;
                double rej2 = PRM(P_MAG_REJECT) * PRM(P_MAG_REJECT);
                calm = d2 <= rej2;
                disturbed = !calm;
                calm_t = calm ? calm_t + dt : 0.0;
                use_mag = calm && calm_t >= PRM(P_MAG_SETTLE_S);
                double beta = dt / (PRM(P_MAG_REF_TAU) + dt);
                if (use_mag) {
                    ref[0] = ref[0] + beta * (mn - ref[0]);
                    ref[1] = ref[1] + beta * (dip - ref[1]);
                }
                if (disturbed) {
                    double cand_norm = np_maximum(cand[0], 1e-9);
                    double f1 = (mn - cand[0]) / (cand_norm * PRM(P_MAG_NORM_TOL));
                    double f2 = (dip - cand[1]) / PRM(P_MAG_DIP_TOL);
                    same = s_cand_ok[i] && (f1 * f1 + f2 * f2) <= rej2;
                    if (same) {
                        cand[0] = cand[0] + beta * (mn - cand[0]);
                        cand[1] = cand[1] + beta * (dip - cand[1]);
                    } else {
                        cand[0] = mn;
                        cand[1] = dip;
                    }
                }
            }
            if (same) {
                double w[3] = {g[0] - b[0], g[1] - b[1], g[2] - b[2]};
                int turning = norm3(w) >= PRM(P_MAG_NEW_MIN_GYR);
                cand_t = cand_t + (turning ? dt : 0.0);
            } else {
                cand_t = 0.0;
            }
            int cand_ok = disturbed;
            accept = disturbed && cand_t >= PRM(P_MAG_NEW_FIELD_S);
            if (accept) {
                ref[0] = cand[0];
                ref[1] = cand[1];
                use_mag = 1;
                cand_t = 0.0;
            }
            for (r = 0; r < 6; r++)
                delta[r] = 0.0;
            if (use_mag) {
                double r2 = PRM(P_MAG_NOISE) * PRM(P_MAG_NOISE) * (1.0 + PRM(P_MAG_ADAPT) * (accept ? 0.0 : d2)) *
                            scale_meas;
                scalar_update(P, delta, 2, 1.0, atan2(m_e[0], m_e[1]), r2, keep2);
            }
            apply_correction(delta, q, ze, b);

            /* at rest the gyroscope measures its bias: z = ω − δ, H = [0 I] */
            if (estimate_bias && at_rest) {
                double rr = PRM(P_REST_BIAS_NOISE) * PRM(P_REST_BIAS_NOISE) * scale_meas;
                double innov[3] = {g[0] - b[0], g[1] - b[1], g[2] - b[2]};
                for (r = 0; r < 6; r++)
                    delta[r] = 0.0;
                for (r = 0; r < 3; r++)
                    scalar_update(P, delta, 3 + r, 1.0, innov[r], rr, keep_all);
                apply_correction(delta, q, ze, b);
            }

            {
                double *Pd = s_P + 36 * i;
                for (r = 0; r < 6; r++) /* stored whole and symmetric, from the upper triangle */
                    for (c = r; c < 6; c++)
                        Pd[6 * r + c] = Pd[6 * c + r] = P[r][c];
            }
            for (r = 0; r < 3; r++) {
                s_gyr_lp[3 * i + r] = gyr_lp[r];
                s_acc_lp[3 * i + r] = acc_lp[r];
            }
            for (r = 0; r < 6; r++)
                z[r] = ze[r];
            s_rest_t[i] = rest_t;
            s_at_rest[i] = (uint8_t)at_rest;
            s_acc_rej[i] = (uint8_t)!use_acc;
            s_mag_dist[i] = (uint8_t)(disturbed && !accept);
            s_ref[2 * i] = ref[0];
            s_ref[2 * i + 1] = ref[1];
            s_ref_ok[i] = (uint8_t)ref_ok;
            s_cand[2 * i] = cand[0];
            s_cand[2 * i + 1] = cand[1];
            s_cand_t[i] = cand_t;
            s_cand_ok[i] = (uint8_t)(cand_ok && !accept);
            s_calm_t[i] = accept ? PRM(P_MAG_SETTLE_S) : calm_t;
            s_heading_age[i] = use_mag ? 0.0 : s_heading_age[i] + dt;
            s_heading_seen[i] = (uint8_t)(s_heading_seen[i] || use_mag);
            s_fused[i] += 1;
        }
    out:
        /* FilterBank._output: the state carried forward by output_lead periods along the rate */
        if (valid) {
            double h = PRM(P_OUTPUT_LEAD) * dt, v[3], e[4], r[4];
            v[0] = (g[0] - b[0]) * h;
            v[1] = (g[1] - b[1]) * h;
            v[2] = (g[2] - b[2]) * h;
            qexp(v, e);
            qmul(s_q + 4 * i, e, r);
            qnormalize(r);
            q_out[4 * j] = r[0];
            q_out[4 * j + 1] = r[1];
            q_out[4 * j + 2] = r[2];
            q_out[4 * j + 3] = r[3];
        } else {
            q_out[4 * j] = s_q[4 * i];
            q_out[4 * j + 1] = s_q[4 * i + 1];
            q_out[4 * j + 2] = s_q[4 * i + 2];
            q_out[4 * j + 3] = s_q[4 * i + 3];
        }
    }
    return 0;
}

/*
 * The same step with its arguments in one struct (one ctypes argument: the Python side keeps
 * the struct and its buffers between calls and only sets what changes).  Every field is 8 bytes.
 */
typedef struct {
    int64_t n, k;
    const int64_t *idx;
    const double *gyr, *acc, *mag, *dt;
    double dt_default, dt_init;
    int64_t estimate_bias;
    void *const *state;
    const double *const *prm;
    uint8_t *mark;
    double *q_out;
} bodycap_step_args;

int bodycap_bank_step_args(const bodycap_step_args *a)
{
    return bodycap_bank_step(a->n, a->k, a->idx, a->gyr, a->acc, a->mag, a->dt, a->dt_default, a->dt_init,
                             (int)a->estimate_bias, a->state, a->prm, a->mark, a->q_out);
}

/*
 * T steps of the same instances, one row of samples after the other, in one call (a whole
 * recording).  Row t reads gyr, acc (and mag, dt when given) at t·3k (t·k for dt) past the struct's
 * pointers and writes q_out at t·4k: the arrays are (T,k,3), (T,k) and (T,k,4).  After each row it
 * copies, where the pointer is not NULL, the instances' state quaternions to q_state (T,k,4), the
 * attitude block P[0:3,0:3] of their covariances to p_att (T,k,3,3), their biases to bias (T,k,3) and
 * their whole 6x6 covariances to p_full (T,k,6,6; what the fixed-interval smoother needs).
 * Every row gives the numbers of one bodycap_bank_step_args call.  Returns 0, or the step's error
 * code for an index out of range or listed twice (checked on the first row: nothing changed).
 */
int bodycap_bank_run(const bodycap_step_args *a, int64_t T, double *q_state, double *p_att, double *bias,
                     double *p_full)
{
    const int64_t k = a->k;
    int64_t t, j;
    double memo[7] = {NAN, NAN, 0.0, 0.0, 0.0, 0.0, 0.0};
    for (t = 0; t < T; t++) {
        int rc = bank_step(a->n, k, a->idx, a->gyr + 3 * k * t, a->acc + 3 * k * t,
                           a->mag ? a->mag + 3 * k * t : NULL, a->dt ? a->dt + k * t : NULL, a->dt_default,
                           a->dt_init, (int)a->estimate_bias, a->state, a->prm, a->mark, a->q_out + 4 * k * t, memo);
        if (rc)
            return rc;
        for (j = 0; j < k; j++) {
            const int64_t i = a->idx[j];
            int r, c;
            if (q_state) {
                const double *q = (const double *)a->state[S_Q] + 4 * i;
                for (r = 0; r < 4; r++)
                    q_state[4 * (k * t + j) + r] = q[r];
            }
            if (p_att) {
                const double *P = (const double *)a->state[S_P] + 36 * i;
                for (r = 0; r < 3; r++)
                    for (c = 0; c < 3; c++)
                        p_att[9 * (k * t + j) + 3 * r + c] = P[6 * r + c];
            }
            if (bias) {
                const double *b = (const double *)a->state[S_BIAS] + 3 * i;
                for (r = 0; r < 3; r++)
                    bias[3 * (k * t + j) + r] = b[r];
            }
            if (p_full) {
                const double *P = (const double *)a->state[S_P] + 36 * i;
                for (r = 0; r < 36; r++)
                    p_full[36 * (k * t + j) + r] = P[r];
            }
        }
    }
    return 0;
}
