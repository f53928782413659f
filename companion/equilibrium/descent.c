/* The descending dynamic equilibrium of one fault pattern as a maximum-weight problem
   (companion.equilibrium.descent): the largest weight W that an equilibrium of eq. (8) within
   the thrust, tilt and gyro bounds can carry; the smallest descent acceleration is then
   a = g - W / M. Compiled by companion.build with the generated layout header des_layout.h
   (offsets DES_PRM_*).

   At attitude (phi, theta) and yaw rate s the effective thrusts are f = A^-1 b with
   b = (W / c, s D n + s^2 n x J n): f_i = W p_i + q_i s + r_i s^2, p_i = (A^-1)_i0 / c > 0.
   Each bound m_i u_min <= f_i <= m_i u_max is then W <= U_i(s) = (hi_i - q_i s - r_i s^2) / p_i
   and W >= L_i(s) = (lo_i - q_i s - r_i s^2) / p_i. For one attitude the largest W is
   max over |s| <= omega_max / c of min_i U_i(s) where min_i U_i >= max_i L_i: it lies at an
   end of the interval, a stationary point of one U_i, or where two of the U_i, L_j cross
   (roots of quadratics, exact). The attitude is searched on a grid over [-tau, tau]^2 and
   refined by nested grids around the best samples of distinct basins. */
#include <math.h>

#include "des_layout.h"

#define FEAS_TOL 1e-9   /* N: bound tolerance of the candidates, as the hover search's */

typedef struct { double p[4], q[4], r[4], lo[4], hi[4], smax; } attitude_terms;

static void terms(const double *prm, double wmax, double ph, double th, attitude_terms *t)
{
    const double *ai = prm + DES_PRM_ALLOCATION_INVERSE, *jj = prm + DES_PRM_INERTIA_KGM2, *dd = prm + DES_PRM_DRAG;
    double sp = sin(ph), cp = cos(ph), st = sin(th), ct = cos(th);
    double n[3] = {-st, sp * ct, cp * ct}, c = cp * ct;
    double jn[3] = {jj[0] * n[0], jj[1] * n[1], jj[2] * n[2]};
    double gy[3] = {n[1] * jn[2] - n[2] * jn[1], n[2] * jn[0] - n[0] * jn[2], n[0] * jn[1] - n[1] * jn[0]};
    for (int i = 0; i < 4; i++) {
        const double *row = ai + 4 * i;
        t->p[i] = row[0] / c;
        t->q[i] = row[1] * dd[0] * n[0] + row[2] * dd[1] * n[1] + row[3] * dd[2] * n[2];
        t->r[i] = row[1] * gy[0] + row[2] * gy[1] + row[3] * gy[2];
        t->lo[i] = prm[DES_PRM_EFFECTIVE_MIN_N + i];
        t->hi[i] = prm[DES_PRM_EFFECTIVE_MAX_N + i];
    }
    t->smax = wmax / c;
}

/* W at yaw rate s: min U_i if it is >= max L_i (within the tolerance), else -inf */
static double weight_at(const attitude_terms *t, double s)
{
    double u = INFINITY, l = -INFINITY;
    for (int i = 0; i < 4; i++) {
        double h = t->q[i] * s + t->r[i] * s * s;
        double ui = (t->hi[i] + FEAS_TOL - h) / t->p[i], li = (t->lo[i] - FEAS_TOL - h) / t->p[i];
        if (ui < u) u = ui;
        if (li > l) l = li;
    }
    return u >= l ? u : -INFINITY;
}

static void consider(const attitude_terms *t, double s, double *best_w, double *best_s)
{
    if (!(fabs(s) <= t->smax)) return;
    double w = weight_at(t, s);
    if (w > *best_w || (w == *best_w && fabs(s) < fabs(*best_s))) { *best_w = w; *best_s = s; }
}

/* roots of a2 s^2 + a1 s + a0 = 0 as candidates */
static void consider_roots(const attitude_terms *t, double a2, double a1, double a0, double *bw, double *bs)
{
    if (fabs(a2) < 1e-300) {
        if (fabs(a1) > 1e-300) consider(t, -a0 / a1, bw, bs);
        return;
    }
    double disc = a1 * a1 - 4.0 * a2 * a0;
    if (disc < 0.0) return;
    double sq = sqrt(disc), qq = -0.5 * (a1 + (a1 >= 0.0 ? sq : -sq));
    consider(t, qq / a2, bw, bs);
    if (qq != 0.0) consider(t, a0 / qq, bw, bs);
}

/* the largest weight (N) at attitude (ph, th) and its yaw rate; -inf when none */
static double best_at(const double *prm, double wmax, double ph, double th, double *s_out)
{
    attitude_terms t;
    terms(prm, wmax, ph, th, &t);
    double bw = -INFINITY, bs = 0.0;
    consider(&t, 0.0, &bw, &bs);
    consider(&t, t.smax, &bw, &bs);
    consider(&t, -t.smax, &bw, &bs);
    for (int i = 0; i < 4; i++) {
        if (t.r[i] != 0.0) consider(&t, -t.q[i] / (2.0 * t.r[i]), &bw, &bs);
        for (int j = 0; j < 4; j++) {
            if (j == i) continue;
            /* U_i = U_j (j > i only) and U_i = L_j: (B_i - B_j)/..., with B the bound over p */
            double a2 = t.r[j] / t.p[j] - t.r[i] / t.p[i], a1 = t.q[j] / t.p[j] - t.q[i] / t.p[i];
            if (j > i) consider_roots(&t, a2, a1, t.hi[i] / t.p[i] - t.hi[j] / t.p[j], &bw, &bs);
            consider_roots(&t, a2, a1, t.hi[i] / t.p[i] - t.lo[j] / t.p[j], &bw, &bs);
        }
    }
    *s_out = bs;
    return bw;
}

/* The maximum-weight equilibrium of one pattern. prm: DES_PRM layout (the effective thrust bounds
   m_i u_min, m_i u_max set; the weight unused). wmax: gyro limit (rad/s) on |omega_3| = |s| c;
   tau: tilt bound (rad). grid: attitude samples per axis. zoom_to: the refinement stops at this
   attitude step (rad). out: (W (N), phi, theta, s); W = -inf when no attitude has a feasible yaw rate. */
void des_max_weight(const double *prm, double wmax, double tau, int grid, double zoom_to, double *out)
{
    enum { STARTS = 3 };
    double sw[STARTS], sph[STARTS], sth[STARTS], ss[STARTS];
    for (int k = 0; k < STARTS; k++) { sw[k] = -INFINITY; sph[k] = sth[k] = ss[k] = 0.0; }
    const double h0 = 2.0 * tau / (grid - 1);
    /* coarse grid: keep the best sample of up to STARTS basins (more than 3 grid steps apart) */
    for (int a = 0; a < grid; a++) {
        for (int b = 0; b < grid; b++) {
            double ph = -tau + h0 * a, th = -tau + h0 * b, s;
            double w = best_at(prm, wmax, ph, th, &s);
            if (!(w > -INFINITY)) continue;
            int near = -1;
            for (int k = 0; k < STARTS; k++)
                if (sw[k] > -INFINITY && fabs(sph[k] - ph) <= 3 * h0 && fabs(sth[k] - th) <= 3 * h0) { near = k; break; }
            if (near >= 0) {
                if (w > sw[near]) { sw[near] = w; sph[near] = ph; sth[near] = th; ss[near] = s; }
                continue;
            }
            int worst = 0;
            for (int k = 1; k < STARTS; k++) if (sw[k] < sw[worst]) worst = k;
            if (w > sw[worst]) { sw[worst] = w; sph[worst] = ph; sth[worst] = th; ss[worst] = s; }
        }
    }
    double bw = -INFINITY, bph = 0.0, bth = 0.0, bs = 0.0;
    for (int k = 0; k < STARTS; k++) {
        if (!(sw[k] > -INFINITY)) continue;
        double w = sw[k], ph = sph[k], th = sth[k], s = ss[k];
        for (double h = h0; h > zoom_to; h /= 3.0) {   /* nested 7 x 7 grids, 3x finer per level */
            double cph = ph, cth = th;
            for (int a = -3; a <= 3; a++) {
                for (int b = -3; b <= 3; b++) {
                    double p2 = cph + h * a / 3.0, t2 = cth + h * b / 3.0, s2;
                    if (fabs(p2) > tau || fabs(t2) > tau) continue;
                    double w2 = best_at(prm, wmax, p2, t2, &s2);
                    if (w2 > w) { w = w2; ph = p2; th = t2; s = s2; }
                }
            }
        }
        if (w > bw) { bw = w; bph = ph; bth = th; bs = s; }
    }
    out[0] = bw; out[1] = bph; out[2] = bth; out[3] = bs;
}

/* des_max_weight for count patterns: bounds (count x 8: m_i u_min, then m_i u_max), out count x 4 */
void des_max_weight_batch(const double *prm_template, int count, const double *bounds, double wmax, double tau, int grid,
                          double zoom_to, double *out)
{
    double prm[DES_PRM_SIZE];
    for (int k = 0; k < DES_PRM_SIZE; k++) prm[k] = prm_template[k];
    for (int c = 0; c < count; c++) {
        for (int i = 0; i < 4; i++) {
            prm[DES_PRM_EFFECTIVE_MIN_N + i] = bounds[8 * c + i];
            prm[DES_PRM_EFFECTIVE_MAX_N + i] = bounds[8 * c + 4 + i];
        }
        des_max_weight(prm, wmax, tau, grid, zoom_to, out + 4 * c);
    }
}
