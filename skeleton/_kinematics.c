/* Forward kinematics and joint angles of stacked segment orientations: the compiled twin of
 * skeleton.kinematics.KinematicsPlan (positions / angles), which is the reference and the
 * fallback; tests/skeleton/test_kinematics_kernel.py holds the two equal.
 *
 * Plain C99, no Python C-API: loaded with ctypes (estimators.native).  Arrays are C-contiguous
 * doubles / int64; n frames (leading axes flattened), S segments in model order (parents before
 * children), J joints.  Quaternions are [w, x, y, z], unit (the caller normalises) or NaN; NaN
 * propagates to everything that depends on it, as in numpy.
 */
#include <math.h>
#include <stdint.h>

#define BODYCAP_KIN_ABI 1

#ifndef BODYCAP_KIN_SRC_SHA
#define BODYCAP_KIN_SRC_SHA "unknown"
#endif

int bodycap_kin_abi(void) { return BODYCAP_KIN_ABI; }

/* sha256 of this file at build time (setup.py), so a stale build is noticed and not used */
const char *bodycap_kin_source_sha(void) { return BODYCAP_KIN_SRC_SHA; }

/* rotation matrix of q, as estimators.quaternion.to_matrix (R v = q v q*) */
static void to_matrix(const double *q, double r[3][3]) {
    const double w = q[0], x = q[1], y = q[2], z = q[3];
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

/* positions (n,S,3): pos[root] = root[f] (root_stride 0: one root for every frame), every other
 * segment pos[parent] + R(q[parent]) offset[s]; parent[s] < s for s > 0 (model order) */
void bodycap_kin_positions(int64_t n, int64_t S, const double *q, const int64_t *parent,
                           const double *offsets, const double *root, int64_t root_stride, double *pos) {
    for (int64_t f = 0; f < n; ++f) {
        const double *qf = q + f * S * 4;
        double *pf = pos + f * S * 3;
        const double *rf = root + f * root_stride;
        pf[0] = rf[0];
        pf[1] = rf[1];
        pf[2] = rf[2];
        for (int64_t s = 1; s < S; ++s) {
            const int64_t p = parent[s];
            double r[3][3];
            to_matrix(qf + p * 4, r);
            const double *o = offsets + s * 3;
            for (int a = 0; a < 3; ++a)
                pf[s * 3 + a] = pf[p * 3 + a] + (r[a][0] * o[0] + r[a][1] * o[1] + r[a][2] * o[2]);
        }
    }
}

static double clip1(double v) { return v > 1.0 ? 1.0 : (v < -1.0 ? -1.0 : v); } /* NaN stays NaN */

/* joint angles (n,J,3) in degrees: relative rotation q[jp]* ⊗ q[jc] decomposed in the intrinsic
 * Tait-Bryan sequence axes[j] = (i, j, k) (as skeleton.kinematics._tait_bryan), times signs[j] */
void bodycap_kin_angles(int64_t n, int64_t S, int64_t J, const double *q, const int64_t *jp,
                        const int64_t *jc, const int64_t *axes, const double *signs, double *deg) {
    const double to_deg = 180.0 / 3.14159265358979323846;
    for (int64_t f = 0; f < n; ++f) {
        const double *qf = q + f * S * 4;
        for (int64_t j = 0; j < J; ++j) {
            const double *a = qf + jp[j] * 4, *b = qf + jc[j] * 4;
            const double pw = a[0], px = -a[1], py = -a[2], pz = -a[3]; /* conjugate of the parent */
            const double qw = b[0], qx = b[1], qy = b[2], qz = b[3];
            const double rel[4] = {
                pw * qw - px * qx - py * qy - pz * qz,
                pw * qx + px * qw + py * qz - pz * qy,
                pw * qy - px * qz + py * qw + pz * qx,
                pw * qz + px * qy - py * qx + pz * qw,
            };
            double r[3][3];
            to_matrix(rel, r);
            const int64_t i = axes[j * 3], m = axes[j * 3 + 1], k = axes[j * 3 + 2];
            const double sgn = ((m - i + 3) % 3 == 1) ? 1.0 : -1.0;
            const double raw[3] = {
                atan2(-sgn * r[m][k], r[k][k]),
                asin(clip1(sgn * r[i][k])),
                atan2(-sgn * r[i][m], r[i][i]),
            };
            double *out = deg + (f * J + j) * 3;
            for (int c = 0; c < 3; ++c)
                out[c] = raw[c] * signs[j * 3 + c] * to_deg;
        }
    }
}
