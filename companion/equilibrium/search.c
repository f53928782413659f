/* The global search of the optimal dynamic equilibrium (companion.equilibrium.solver): the roots
   of the bound quadratics on an attitude grid, the tube of two weak rotors and the nested-grid
   refinement. Compiled by companion.build with the generated layout header des_layout.h. */
#include <math.h>
#include <stdlib.h>

#include "des_layout.h"

/* p: the problem vector, offsets DES_PRM_* (companion.equilibrium.kernels.PROBLEM_LAYOUT) */

static void coeffs(const double *p, double ph, double th, double *c, double f0[4], double f1[4], double f2[4])
{
    double sp = sin(ph), cp = cos(ph), st = sin(th), ct = cos(th);
    double n1 = -st, n2 = sp * ct, n3 = cp * ct;
    double jx = p[DES_PRM_INERTIA_KGM2], jy = p[DES_PRM_INERTIA_KGM2 + 1], jz = p[DES_PRM_INERTIA_KGM2 + 2];
    double g[3] = {(jz - jy) * n2 * n3, (jx - jz) * n3 * n1, (jy - jx) * n1 * n2};
    double dn[3] = {p[DES_PRM_DRAG] * n1, p[DES_PRM_DRAG + 1] * n2, p[DES_PRM_DRAG + 2] * n3};
    const double *a = p + DES_PRM_ALLOCATION_INVERSE;
    *c = n3;
    for (int i = 0; i < 4; i++) {
        f0[i] = a[4 * i] * p[DES_PRM_WEIGHT_N] / n3;
        f1[i] = a[4 * i + 1] * dn[0] + a[4 * i + 2] * dn[1] + a[4 * i + 3] * dn[2];
        f2[i] = a[4 * i + 1] * g[0] + a[4 * i + 2] * g[1] + a[4 * i + 3] * g[2];
    }
}

/* w_r r^2 with r = g tan(alpha) / s^2 the radius the centre of mass circles at tilt alpha (cos alpha
   = c) and yaw rate s: 0 when level, inf for a tilt without spin (it accelerates sideways). */
static double radius_term(const double *p, double c, double s)
{
    double w = p[DES_PRM_RADIUS_WEIGHT], t2 = 1.0 - c * c;
    if (!(w > 0.0) || !(t2 > 0.0)) return 0.0;
    double s2 = s * s;
    if (!(s2 > 0.0)) return INFINITY;
    double g = p[DES_PRM_GRAVITY_MPS2];
    return w * g * g * t2 / (c * c * s2 * s2);
}

static void score(const double *p, double c, const double *f0, const double *f1, const double *f2,
                  double s, double *J, double *V)
{
    double v = -INFINITY, sum = 0.0;
    for (int i = 0; i < 4; i++) {
        double f = f0[i] + (f1[i] + f2[i] * s) * s;
        double lo = p[DES_PRM_EFFECTIVE_MIN_N + i] - f, hi = f - p[DES_PRM_EFFECTIVE_MAX_N + i];
        if (lo > v) v = lo;
        if (hi > v) v = hi;
        sum += f * f;
    }
    *J = (s * c) * (s * c) + p[DES_PRM_BETA] * sum + radius_term(p, c, s);
    *V = v;
}

/* One attitude: the feasible yaw rate of least cost (J = inf if none) and the least-violation one. */
static void scan_point(const double *p, double ph, double th, int want_lv,
                       double *s_best, double *j_best, double *s_lv, double *v_lv)
{
    double c, f0[4], f1[4], f2[4], cand[19];
    int m = 0;
    coeffs(p, ph, th, &c, f0, f1, f2);
    cand[m++] = 0.0;
    if (p[DES_PRM_RADIUS_WEIGHT] > 0.0 && c < 1.0) {
        /* the stationary points of c^2 s^2 + w_r g^2 (1 - c^2) / (c^2 s^4) in s: an interior optimum
           of the radius term against the spin (beta's tie-break aside) */
        double g = p[DES_PRM_GRAVITY_MPS2];
        double s6 = 2.0 * p[DES_PRM_RADIUS_WEIGHT] * g * g * (1.0 - c * c) / (c * c * c * c);
        double st = pow(s6, 1.0 / 6.0);
        cand[m++] = st;
        cand[m++] = -st;
    }
    for (int i = 0; i < 4; i++) {
        for (int side = 0; side < 2; side++) {
            double b = side ? p[DES_PRM_EFFECTIVE_MAX_N + i] : p[DES_PRM_EFFECTIVE_MIN_N + i];
            if (side && p[DES_PRM_EFFECTIVE_MAX_N + i] == p[DES_PRM_EFFECTIVE_MIN_N + i]) break;
            double qa = f2[i], qb = f1[i], qc = f0[i] - b;
            double disc = qb * qb - 4.0 * qa * qc;
            if (disc < 0.0) continue;
            double sq = sqrt(disc);
            double q = -0.5 * (qb + (qb >= 0.0 ? sq : -sq));
            if (fabs(qa) > 1e-300) cand[m++] = q / qa;
            if (fabs(q) > 1e-300) cand[m++] = qc / q;
        }
    }
    double bs = 0.0, bj = INFINITY, vs = 0.0, bv = INFINITY;
    for (int r = 0; r < m; r++) {
        double J, V, w3 = cand[r] * c;
        if (!want_lv) {
            /* cost only: skip what cannot beat the best, stop at the first violated bound */
            if (w3 * w3 >= bj) continue;
            int ok = 1;
            for (int i = 0; i < 4 && ok; i++) {
                double f = f0[i] + (f1[i] + f2[i] * cand[r]) * cand[r];
                ok = f >= p[DES_PRM_EFFECTIVE_MIN_N + i] - p[DES_PRM_TOLERANCE_N] && f <= p[DES_PRM_EFFECTIVE_MAX_N + i] + p[DES_PRM_TOLERANCE_N];
            }
            if (!ok) continue;
        }
        score(p, c, f0, f1, f2, cand[r], &J, &V);
        if (V <= p[DES_PRM_TOLERANCE_N] && J < bj) { bj = J; bs = cand[r]; }
        if (V < bv) { bv = V; vs = cand[r]; }
    }
    *s_best = bs; *j_best = bj; *s_lv = vs; *v_lv = want_lv ? bv : INFINITY;
}

/* out (n x 4): s_best, J_best (inf if none feasible), s_leastviol, V_least (N; inf unless want_lv). */
void des_scan(int n, const double *phi, const double *theta, const double *p, int want_lv, double *out)
{
    for (int k = 0; k < n; k++)
        scan_point(p, phi[k], theta[k], want_lv, out + 4 * k, out + 4 * k + 1, out + 4 * k + 2, out + 4 * k + 3);
}

static double resultant_at(const double *p, double ph, double th, int i, double bi, int j, double bj,
                           double *s_out, double *c_out, double f0[4], double f1[4], double f2[4])
{
    double c;
    coeffs(p, ph, th, &c, f0, f1, f2);
    double a1 = f2[i], b1 = f1[i], c1 = f0[i] - bi, a2 = f2[j], b2 = f1[j], c2 = f0[j] - bj;
    double x = a1 * c2 - a2 * c1, y = a1 * b2 - a2 * b1, z = b1 * c2 - b2 * c1;
    double den = a2 * b1 - a1 * b2;
    *s_out = fabs(den) > 1e-300 ? x / den : NAN;
    *c_out = c;
    return x * x - y * z;
}

static double resultant_coef(const double *f0, const double *f1, const double *f2, int i, double bi, int j, double bj)
{
    double a1 = f2[i], b1 = f1[i], c1 = f0[i] - bi, a2 = f2[j], b2 = f1[j], c2 = f0[j] - bj;
    double x = a1 * c2 - a2 * c1, y = a1 * b2 - a2 * b1, z = b1 * c2 - b2 * c1;
    return x * x - y * z;
}

/* Where rotor i's thrust sits on bound bi and rotor j's on bj along one segment with end
   resultants ra, rb of opposite signs: a zero of the resultant of the two quadratics in s.
   o = (phi, theta, s, J, V); returns 0 if none. */
static int tube_segment(const double *p, double ph0, double th0, double ph1, double th1,
                        int i, double bi, int j, double bj, double ra, double rb, double *o)
{
    double f0[4], f1[4], f2[4], s, c;
    double dp = ph1 - ph0, dt = th1 - th0;
    if (!(ra * rb < 0.0)) return 0;
    double ta = 0.0, tb = 1.0, t;
    for (int it = 0; it < 80 && tb - ta > 1e-15; it++) {   /* Illinois regula falsi */
        t = (ta * rb - tb * ra) / (rb - ra);
        if (!(t > ta && t < tb)) t = 0.5 * (ta + tb);
        double rt = resultant_at(p, ph0 + t * dp, th0 + t * dt, i, bi, j, bj, &s, &c, f0, f1, f2);
        if (rt == 0.0) { ta = tb = t; break; }
        if ((rt > 0.0) == (ra > 0.0)) { ta = t; ra = rt; rb *= 0.5; }
        else { tb = t; rb = rt; ra *= 0.5; }
    }
    t = 0.5 * (ta + tb);
    double ph = ph0 + t * dp, th = th0 + t * dt, J, V;
    resultant_at(p, ph, th, i, bi, j, bj, &s, &c, f0, f1, f2);
    if (isnan(s)) return 0;
    score(p, c, f0, f1, f2, s, &J, &V);
    o[0] = ph; o[1] = th; o[2] = s; o[3] = V <= p[DES_PRM_TOLERANCE_N] ? J : INFINITY; o[4] = V;
    return 1;
}

/* Tube points on the edges of an na x nb attitude grid (row-major nodes phi, theta) for npair
   bound pairs (pi[2k], pb[2k]; pi[2k+1], pb[2k+1]). Writes up to cap rows (phi, theta, s, J, V)
   and returns their number. */
int des_tube_grid(const double *p, int na, int nb, const double *phi, const double *theta,
                  int npair, const int *pi, const double *pb, double *rows, int cap)
{
    int nn = na * nb, count = 0;
    double *coef = malloc(sizeof(double) * 12 * nn);
    double *res = malloc(sizeof(double) * nn);
    if (!coef || !res) { free(coef); free(res); return -1; }
    for (int k = 0; k < nn; k++) {
        double c;
        coeffs(p, phi[k], theta[k], &c, coef + 12 * k, coef + 12 * k + 4, coef + 12 * k + 8);
    }
    for (int q = 0; q < npair; q++) {
        int i = pi[2 * q], j = pi[2 * q + 1];
        double bi = pb[2 * q], bj = pb[2 * q + 1];
        for (int k = 0; k < nn; k++)
            res[k] = resultant_coef(coef + 12 * k, coef + 12 * k + 4, coef + 12 * k + 8, i, bi, j, bj);
        for (int a = 0; a < na; a++) {
            for (int b = 0; b < nb; b++) {
                int k = a * nb + b;
                for (int dir = 0; dir < 2; dir++) {
                    int k1 = dir ? k + 1 : k + nb;
                    if ((dir && b + 1 >= nb) || (!dir && a + 1 >= na)) continue;
                    if (!(res[k] * res[k1] < 0.0)) continue;
                    if (count >= cap) goto done;
                    if (tube_segment(p, phi[k], theta[k], phi[k1], theta[k1], i, bi, j, bj, res[k], res[k1], rows + 5 * count))
                        count++;
                }
            }
        }
    }
done:
    free(coef); free(res);
    return count;
}

static double clampd(double x, double lim) { return x < -lim ? -lim : (x > lim ? lim : x); }

static void take(double *lvl, const double *o, int *feasible_seen)
{
    if (isfinite(o[3]) && (!*feasible_seen || o[3] < lvl[3])) {
        *feasible_seen = 1;
        for (int q = 0; q < 5; q++) lvl[q] = o[q];
    } else if (!*feasible_seen && o[4] < lvl[4]) {
        for (int q = 0; q < 5; q++) lvl[q] = o[q];
    }
}

/* Nested-grid refinement of best = (phi, theta, s, J, V) in place: a points x points attitude
   grid of half-width h around the current best (plus the tube points on its edges for the
   npair bound pairs), h shrinking by 2/(points-1) per level until h < hmin.
   by_cost = 0 minimises V until a feasible point appears, then J. */
void des_zoom(const double *p, double tau, double h, double hmin, int points, int npair,
              const int *pi, const double *pb, int by_cost, double *best)
{
    enum { MAXP = 15, CAP = 2 * MAXP * MAXP * 32 };
    double off[MAXP], phi[MAXP * MAXP], theta[MAXP * MAXP];
    static double rows[5 * CAP];
    if (points > MAXP) points = MAXP;
    if (npair > 32) npair = 32;
    for (int a = 0; a < points; a++) off[a] = -1.0 + 2.0 * a / (points - 1);
    while (h > hmin) {
        double lvl[5];
        for (int q = 0; q < 5; q++) lvl[q] = best[q];
        int feasible_seen = by_cost;
        for (int a = 0; a < points; a++) {
            for (int b = 0; b < points; b++) {
                double o[5];
                int k = a * points + b;
                phi[k] = clampd(best[0] + h * off[a], tau);
                theta[k] = clampd(best[1] + h * off[b], tau);
                double sb, jb, sv, vv;
                scan_point(p, phi[k], theta[k], !feasible_seen, &sb, &jb, &sv, &vv);
                o[0] = phi[k]; o[1] = theta[k];
                if (isfinite(jb)) { o[2] = sb; o[3] = jb; o[4] = 0.0; }
                else { o[2] = sv; o[3] = INFINITY; o[4] = vv; }
                take(lvl, o, &feasible_seen);
            }
        }
        if (npair > 0) {
            int n = des_tube_grid(p, points, points, phi, theta, npair, pi, pb, rows, CAP);
            for (int r = 0; r < n; r++) take(lvl, rows + 5 * r, &feasible_seen);
        }
        by_cost = feasible_seen;
        for (int q = 0; q < 5; q++) best[q] = lvl[q];
        h *= 2.0 / (points - 1);
    }
}
