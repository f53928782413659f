/* The per-sample arithmetic of companion/diagnosis.py (its docstring is the method's): eq. (6)'s
 * least-squares thrusts from one IMU interval, the low-passes of the thrust and the command, their
 * ratio and the weighted low-pass of m_hat. The decisions around it (gaps, skipped and saturated
 * samples, the collective scale, the isolation and the events) stay in Python.
 *
 * The layouts of the three double arrays are companion/diagnosis.py's, written as diag_layout.h. */
#include <math.h>

#include "diag_layout.h"

static double clip(double x, double lo, double hi) {
    x = x > lo ? x : lo;
    return x < hi ? x : hi;
}

/* A first-order low-pass step of the four values at st + value towards x (its first call takes x). */
static void low_pass(double* st, int value, int has, const double* x, double gain) {
    double* v = st + value;
    if (st[has] == 0.0) {
        for (int i = 0; i < 4; ++i) v[i] = x[i];
        st[has] = 1.0;
        return;
    }
    for (int i = 0; i < 4; ++i) v[i] = v[i] + gain * (x[i] - v[i]);
}

/* eq. (6): the effective thrusts f (4, N) for the body-z specific force fz (m/s^2), the mass (kg), the rate w
 * (rad/s) and its derivative a (rad/s^2), the external torque e (N m), without the rotor lost (index; -1:
 * none). Returns the yaw torque (N m) the other three do not explain with a rotor lost, else 0. */
static double thrust_estimate(const double* cfg, double fz, double mass, const double* w, const double* a,
                              const double* e, int lost, double* f) {
    const double* j = cfg + DIAG_CFG_INERTIA_KGM2;
    const double* d = cfg + DIAG_CFG_DRAG;
    /* the thrust and the torques the rotors must have produced:
     * (mass a_z, J omega_dot + D omega + omega x J omega - tau_ext), J diagonal */
    const double b[4] = {
        fz * mass,
        j[0] * a[0] + d[0] * w[0] + (j[2] - j[1]) * w[1] * w[2] - e[0],
        j[1] * a[1] + d[1] * w[1] + (j[0] - j[2]) * w[2] * w[0] - e[1],
        j[2] * a[2] + d[2] * w[2] + (j[1] - j[0]) * w[0] * w[1] - e[2],
    };
    if (lost < 0) {
        const double* p = cfg + DIAG_CFG_PSEUDOINVERSE;
        for (int r = 0; r < 4; ++r) f[r] = p[4 * r] * b[0] + p[4 * r + 1] * b[1] + p[4 * r + 2] * b[2] + p[4 * r + 3] * b[3];
        return 0.0;
    }
    /* the other three fitted to the specific-force, roll and pitch rows; the yaw row's remainder */
    const double* s = cfg + DIAG_CFG_WITHOUT + lost * DIAG_WITHOUT_SIZE;
    const double* yaw = s + 9;
    const double* others = s + 12;
    double yaw_made = 0.0;
    for (int r = 0; r < 4; ++r) f[r] = 0.0;
    for (int r = 0; r < 3; ++r) {
        const double fr = s[3 * r] * b[0] + s[3 * r + 1] * b[1] + s[3 * r + 2] * b[2];
        f[(int)others[r]] = fr;
        yaw_made += yaw[r] * fr;
    }
    return b[3] - yaw_made;
}

/* thrust_estimate for Python (ThrustEstimator): in = (fz, mass, w 3, a 3, e 3, lost) */
double ftc_diagnosis_thrusts(const double* cfg, const double* in, double* f) {
    return thrust_estimate(cfg, in[0], in[1], in + 2, in + 5, in + 8, (int)in[11], f);
}

void ftc_diagnosis_step(const double* cfg, double* st, const double* in) {
    const double dt = in[DIAG_IN_DT_S];
    const double* rate = in + DIAG_IN_RATE_RADPS;
    const double* prev = in + DIAG_IN_PREVIOUS_RATE_RADPS;
    /* the difference quotient is the interval mean: the rate terms at the midpoint */
    double w[3], a[3];
    for (int i = 0; i < 3; ++i) {
        w[i] = 0.5 * (rate[i] + prev[i]);
        a[i] = (rate[i] - prev[i]) / dt;
    }
    double f[4];
    const int lost = (int)in[DIAG_IN_LOST];
    const double yaw = thrust_estimate(cfg, in[DIAG_IN_SPECIFIC_FORCE_Z_MPS2], in[DIAG_IN_MASS_KG], w, a,
                                       in + DIAG_IN_EXTERNAL_TORQUE_NM, lost, f);
    if (lost >= 0) st[DIAG_ST_UNEXPLAINED_YAW_TORQUE_NM] = yaw;
    /* f_hat is linear in the measurements, so filtering it is the LPF of Fig. 2; the command alike */
    const double gain = 1.0 - exp(-dt / cfg[DIAG_CFG_FILTER_TIME_CONSTANT_S]);
    low_pass(st, DIAG_ST_THRUST_N, DIAG_ST_HAS_THRUST, f, gain);
    low_pass(st, DIAG_ST_COMMAND_N, DIAG_ST_HAS_COMMAND, in + DIAG_IN_COMMAND_N, gain);
    const double* fl = st + DIAG_ST_THRUST_N;
    const double* ul = st + DIAG_ST_COMMAND_N;
    double* m = st + DIAG_ST_EFFECTIVENESS;
    const double tau = cfg[DIAG_CFG_EFFECTIVENESS_TIME_CONSTANT_S];
    for (int i = 0; i < 4; ++i) {
        /* the ratio's step bounded symmetrically about m_hat; its low-pass weighted by (u / u_inf)^2 */
        const double ratio = clip(fl[i] / (ul[i] >= 1e-6 ? ul[i] : 1e-6), m[i] - 1.0, m[i] + 1.0);
        double q = ul[i] / cfg[DIAG_CFG_INFORMATIVE_THRUST_N];
        q *= q;
        const double weight = 1.0 <= q ? 1.0 : q;
        const double next = m[i] + (1.0 - exp(-dt * weight / tau)) * (ratio - m[i]);
        m[i] = next >= 0.0 ? next : 0.0;
    }
    if (lost >= 0) m[lost] = 0.0;
}
