/* C/GMRES (Ohtsuka 2004) with condensed multiple shooting; see cgmres.h.
 *
 * Continuation: the KKT residual F(t) of the discretised problem is made to obey
 * dF/dt = -zeta F. With a forward-difference step h the solution rate Udot solves
 *
 *   [F_u(t+h, x+h xdot, U+h Udot) - F_u(t+h, x+h xdot, U)] / h
 *       = [(1 - h zeta) F_u(t, x, U) - F_u(t+h, x+h xdot, U)] / h,
 *
 * a linear system solved by matrix-free GMRES (k_max iterations at most).
 *
 * Multiple shooting (condensed): the predicted states X and costates L are continuation
 * variables too. Their residuals F_x (state continuity) and F_l (costate recursion)
 * are not driven to zero at once; the recursions that evaluate F_u at t+h are solved for
 * X, L such that F_x(t+h) = (1 - h zeta) F_x(t), F_l(t+h) = (1 - h zeta) F_l(t), i.e.
 * they also decay at rate zeta. GMRES still runs over U only. A measured state that
 * departs from the prediction therefore enters as a residual F_x of the first stage and
 * is absorbed over ~1/zeta instead of being propagated through the whole horizon at once.
 *
 * Single shooting: X and L are recomputed from U by the recursions with zero residual.
 */
#ifndef _POSIX_C_SOURCE
#define _POSIX_C_SOURCE 199309L /* clock_gettime under -std=c99 */
#endif
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "cgmres.h"
#include "ftc_nmpc_dims.h"

#define NX FTC_NX
#define NV FTC_NV
#define NP FTC_NP
#define NU 4

enum { FN_F, FN_HXU, FN_PHIX, FN_HV0, FN_HV0JAC, FN_LIN, FN_PHIXX, FN_FORWARD, FN_BACKWARD, FN_COUNT };

struct ftc_nmpc {
    ftc_nmpc_settings s;
    int n;          /* grid points */
    int dim;        /* n * NV, size of U */
    int gdim;       /* size of the GMRES unknown: n * NU when (u', mu) are eliminated, else dim */
    double t0;      /* time of the reset: horizon origin */
    double growth_per_s; /* the horizon's growth rate since t0 (alpha, or the regrowth after a re-initialisation in flight) */
    double T_start;      /* the horizon at t0 */
    double t_prev;  /* time of the previous update */
    double x_prev[NX];
    int initialised;
    int residual_valid; /* Fu, Fx, Fl hold the residual at (t_prev, x_prev, P0) of the current solution */

    double *U, *X, *L, *Udot;       /* solution and last solution rate */
    double *P0, *P1, *Pa, *Pb;      /* parameters: previous/new update, at tau, at tau + h */
    double *Fu, *Fx, *Fl;           /* residuals at (tau, x) */
    double *Fu1;                    /* F_u of the rollout at (tau+h, x+h xdot, U) */
    double *Fu1g, *Fg;              /* their GMRES-space rows */
    double *Fut, *Ut, *Xr, *Lr;     /* scratch for matrix-vector products */
    double *V, *Hm, *cs, *sn, *g, *y, *b, *r;  /* GMRES */
    double *Minv, *z;               /* diagonal right preconditioner and its product */
    /* the Riccati preconditioner (settings.preconditioner), per stage k: the nonzeros of dt_k f_x
     * (A_k = I + dt_k f_x) and of B_k = dt_k f_u, P_{k+1} B_k (NX x NU), S_k^-1 (NU x NU),
     * K_k (NU x NX); column-major */
    double *RA, *RB, *RPB, *RSi, *RK;
    double *Aux;                    /* per stage, the rollout's lambda-independent values (FTC_NAUX) */
    int riccati_ready;              /* they hold a factorisation (else the diagonal is used) */
    int riccati_age;                /* continuation steps since it was made */
    int riccati_iterations;         /* GMRES iterations of the last continuation step with it */
    double *Ub, *Xb, *Lb;           /* the solution before the update, for the safeguard */
    double *Ug;                     /* the last accepted solution (its U): the plan */
    double t_good, T_good;          /* its time and horizon */
    int have_plan;

    /* the cycle budget (cycle_budget_s) */
    double deadline_s;              /* CLOCK_MONOTONIC time the current call ends by; INFINITY: none */
    double step_s, newton_s;        /* duration estimates of one continuation step, one Newton iteration */
    int budget_spent;
    double hold_s;                  /* length of the first stage (the command's hold); 0: uniform grid */
    double interval_s;              /* mean update interval (0: none yet) */

    /* casadi work */
    const double* arg[16];
    double* res[16];
    long long int* iw;
    double* w;
    long long int sz_arg, sz_res;
};

/* ------------------------------------------------------------------ cycle budget */

static double now_s(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static void start_clock(ftc_nmpc* s) {
    s->deadline_s = s->s.cycle_budget_s > 0.0 ? now_s() + s->s.cycle_budget_s : INFINITY;
    s->budget_spent = 0;
}

/* 1 (and the budget marked spent) if work estimated at *estimate_s would end past the deadline.
 * The reserve is 1.5 estimates: a Newton iteration's line search takes 1 to 20 rollouts.
 * Each refusal lowers the estimate by 10 %: it is learned only from work it lets run, so one
 * slow sample (the process preempted mid-iteration) would otherwise forbid that work for good,
 * and the solver, refused every Newton iteration, would never recover (seen in a real-time
 * flight: 1681 of 2000 updates cut, with a median cycle of 1.9 ms). */
static int out_of_time(ftc_nmpc* s, double* estimate_s) {
    if (isinf(s->deadline_s) || now_s() + 1.5 * *estimate_s <= s->deadline_s) return 0;
    s->budget_spent = 1;
    *estimate_s *= 0.9;
    return 1;
}

static double started_s(const ftc_nmpc* s) { return isinf(s->deadline_s) ? 0.0 : now_s(); }

/* The estimate follows the slowest recent duration: a jump up at once, down by 2 % per sample. */
static void learn_duration(const ftc_nmpc* s, double* estimate_s, double start_s) {
    if (isinf(s->deadline_s)) return;
    const double d = now_s() - start_s;
    *estimate_s = d > 0.98 * *estimate_s ? d : 0.98 * *estimate_s;
}

/* ------------------------------------------------------------------ casadi glue */

static void fn_work(int k, long long int* sa, long long int* sr, long long int* si, long long int* sw) {
    switch (k) {
        case FN_F: ftc_nmpc_f_work(sa, sr, si, sw); break;
        case FN_HXU: ftc_nmpc_hxu_work(sa, sr, si, sw); break;
        case FN_PHIX: ftc_nmpc_phix_work(sa, sr, si, sw); break;
        case FN_HV0: ftc_nmpc_hv0_work(sa, sr, si, sw); break;
        case FN_HV0JAC: ftc_nmpc_hv0_jac_work(sa, sr, si, sw); break;
        case FN_LIN: ftc_nmpc_lin_work(sa, sr, si, sw); break;
        case FN_PHIXX: ftc_nmpc_phixx_work(sa, sr, si, sw); break;
        case FN_FORWARD: ftc_nmpc_stage_forward_work(sa, sr, si, sw); break;
        default: ftc_nmpc_stage_backward_work(sa, sr, si, sw); break;
    }
}

/* The hot evaluations pass their arguments in local arrays: once the generated function is
 * inlined (one translation unit with it, see codegen.py; FTC_FLATTEN on the horizon
 * recursions) its per-input null-pointer tests fold away. */
#if defined(__GNUC__)
#define FTC_FLATTEN __attribute__((flatten))
#else
#define FTC_FLATTEN
#endif
static void eval_f(ftc_nmpc* s, const double* x, const double* v, const double* p, double* xdot) {
    const double* arg[3] = {x, v, p};
    double* res[1] = {xdot};
    ftc_nmpc_f(arg, res, s->iw, s->w, 0);
}

static void eval_hxu(ftc_nmpc* s, const double* x, const double* v, const double* lmd, const double* p, double* hx,
                     double* hv) {
    const double* arg[4] = {x, v, lmd, p};
    double* res[2] = {hx, hv};
    ftc_nmpc_hxu(arg, res, s->iw, s->w, 0);
}

/* The rollout's stage with (u', mu) eliminated, split at lambda (companion/nmpc/split.py): the forward
 * recursion's f and the values of H_x, H_u that do not depend on lambda; the backward recursion's rest. */
static void eval_forward(ftc_nmpc* s, const double* x, const double* v, const double* p, double* xdot, double* aux) {
    const double* arg[3] = {x, v, p};
    double* res[2] = {xdot, aux};
    ftc_nmpc_stage_forward(arg, res, s->iw, s->w, 0);
}

static void eval_backward(ftc_nmpc* s, const double* aux, const double* x, const double* v, const double* lmd, const double* p,
                          double* hx, double* hu) {
    const double* arg[5] = {aux, x, v, lmd, p};
    double* res[2] = {hx, hu};
    ftc_nmpc_stage_backward(arg, res, s->iw, s->w, 0);
}

static void eval_phix(ftc_nmpc* s, const double* x, const double* p, double* phix) {
    const double* arg[2] = {x, p};
    double* res[1] = {phix};
    ftc_nmpc_phix(arg, res, s->iw, s->w, 0);
}

static void eval_hv0(ftc_nmpc* s, const double* x, const double* v, const double* p, double* hv, double* jac) {
    s->arg[0] = x; s->arg[1] = v; s->arg[2] = p;
    s->res[0] = hv;
    ftc_nmpc_hv0(s->arg, s->res, s->iw, s->w, 0);
    if (jac) {
        s->res[0] = jac;
        ftc_nmpc_hv0_jac(s->arg, s->res, s->iw, s->w, 0);
    }
}

static void eval_lin(ftc_nmpc* s, const double* x, const double* v, const double* p, double* fx, double* fu, double* lxx) {
    const double* arg[3] = {x, v, p};
    double* res[3] = {fx, fu, lxx};
    ftc_nmpc_lin(arg, res, s->iw, s->w, 0);
}

static void eval_phixx(ftc_nmpc* s, const double* x, const double* p, double* phixx) {
    const double* arg[2] = {x, p};
    double* res[1] = {phixx};
    ftc_nmpc_phixx(arg, res, s->iw, s->w, 0);
}

/* ------------------------------------------------------------------ small helpers */

/* dot(y, z) after y -= a x (x NULL: no update, y only read). Four independent partial sums: without
 * -ffast-math the compiler may not reorder one sum, which would serialise every add on its latency.
 * Under GCC and clang the sums run as two 2-lane vectors (SSE2, NEON): the same products added in
 * the same order, so the same result as the scalar form, in half the instructions. With an update,
 * the step of modified Gram-Schmidt and the next step's dot run in one pass over y. Inlined, the
 * test of x folds away. */
static inline double updated_dot(double* restrict y, double a, const double* restrict x, const double* restrict z, int n) {
    double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;
    int i = 0;
#if defined(__GNUC__)
    typedef double pair __attribute__((vector_size(16)));
    pair s01 = {0.0, 0.0}, s23 = {0.0, 0.0};
    for (; i + 4 <= n; i += 4) {
        pair y01, y23, z01, z23;
        memcpy(&y01, y + i, sizeof y01);
        memcpy(&y23, y + i + 2, sizeof y23);
        if (x) {
            pair x01, x23;
            memcpy(&x01, x + i, sizeof x01);
            memcpy(&x23, x + i + 2, sizeof x23);
            y01 -= a * x01;
            y23 -= a * x23;
            memcpy(y + i, &y01, sizeof y01);
            memcpy(y + i + 2, &y23, sizeof y23);
        }
        memcpy(&z01, z + i, sizeof z01);
        memcpy(&z23, z + i + 2, sizeof z23);
        s01 += y01 * z01;
        s23 += y23 * z23;
    }
    s0 = s01[0], s1 = s01[1], s2 = s23[0], s3 = s23[1];
#else
    for (; i + 4 <= n; i += 4) {
        if (x)
            for (int m = 0; m < 4; ++m) y[i + m] -= a * x[i + m];
        s0 += y[i] * z[i];
        s1 += y[i + 1] * z[i + 1];
        s2 += y[i + 2] * z[i + 2];
        s3 += y[i + 3] * z[i + 3];
    }
#endif
    for (; i < n; ++i) {
        if (x) y[i] -= a * x[i];
        s0 += y[i] * z[i];
    }
    return (s0 + s1) + (s2 + s3);
}

/* a and b may be the same (the norm): updated_dot only reads y without an update */
static double dot(const double* a, const double* b, int n) { return updated_dot((double*)a, 0.0, NULL, b, n); }

/* y -= a x and y += a x over n elements; y and x never overlap (restrict: so they vectorise) */
static void subtract_scaled(double* restrict y, double a, const double* restrict x, int n) {
    for (int i = 0; i < n; ++i) y[i] -= a * x[i];
}

static void add_scaled(double* restrict y, double a, const double* restrict x, int n) {
    for (int i = 0; i < n; ++i) y[i] += a * x[i];
}

static double norm(const double* a, int n) { return sqrt(dot(a, a, n)); }

/* 1 if every element is finite. a - a is 0 for a finite a and NaN for an infinite or NaN one, and a
 * NaN stays in the sum: no branch per element, so it vectorises (a third fewer instructions for the
 * solution's check of every update than isfinite element by element). */
static int all_finite(const double* a, int n) {
    double s0 = 0.0, s1 = 0.0;
    int i = 0;
    for (; i + 2 <= n; i += 2) {
        s0 += a[i] - a[i];
        s1 += a[i + 1] - a[i + 1];
    }
    if (i < n) s0 += a[i] - a[i];
    return s0 + s1 == 0.0;
}

static double horizon(const ftc_nmpc* s, double t) {
    double el = t - s->t0;
    if (el < 0.0) el = 0.0;
    return s->T_start + (s->s.horizon_final_s - s->T_start) * (1.0 - exp(-s->growth_per_s * el));
}

static void fill_params(double* dst, const double* src, int rows) {
    memcpy(dst, src, sizeof(double) * (size_t)rows * NP);
}

/* Initial guess of one stage: thrust u, dummy from the equality, mu from dH/du' = 0. */
static void stage_guess(const ftc_nmpc* s, const double* u, double* v) {
    double ubar = 0.5 * (s->s.thrust_max_n + s->s.thrust_min_n);
    double half = 0.5 * (s->s.thrust_max_n - s->s.thrust_min_n);
    for (int j = 0; j < NU; ++j) {
        double uj = u[j];
        double lo = s->s.thrust_min_n + 0.02 * half, hi = s->s.thrust_max_n - 0.02 * half;
        if (!(uj > lo)) uj = lo;  /* also catches NaN */
        if (uj > hi) uj = hi;
        double d = half * half - (uj - ubar) * (uj - ubar);
        v[j] = uj;
        v[NU + j] = sqrt(d);
        v[2 * NU + j] = 0.0;  /* set by the Newton solve; the weight r' is in the problem */
    }
}

/* (u', mu) of one stage from u on the branch u' > 0: C = 0 gives u' = sqrt(R^2 - (u - u_bar)^2),
 * dH/du' = 0 gives mu = r' / (2 u'). u is kept a hair inside the bounds (u' >= R sqrt(2e-9)). */
static void complete_stage(const ftc_nmpc* s, double* v) {
    static const double r_dummy[NU] = FTC_DUMMY_WEIGHTS;
    const double ubar = 0.5 * (s->s.thrust_max_n + s->s.thrust_min_n);
    const double half = 0.5 * (s->s.thrust_max_n - s->s.thrust_min_n);
    const double dmax = half * (1.0 - 1e-9);
    for (int j = 0; j < NU; ++j) {
        double d = v[j] - ubar;
        d = d < dmax ? d : dmax; /* also maps NaN to the bound; branch-free, so it vectorises */
        d = d > -dmax ? d : -dmax;
        v[j] = ubar + d;
        v[NU + j] = sqrt(half * half - d * d);
        v[2 * NU + j] = r_dummy[j] / (2.0 * v[NU + j]);
    }
}

/* out = base + scale * delta, delta in the GMRES space; completes eliminated stages. ``damp``: a
 * solution update (kept off the bounds), not a difference probe.
 * Flattened: complete_stage inlined, its sqrt/div of successive stages overlap. */
FTC_FLATTEN static void step_solution(const ftc_nmpc* s, const double* base, const double* delta, double scale, int damp, double* out) {
    if (s->s.eliminate_dummy) {
        const double ubar = 0.5 * (s->s.thrust_max_n + s->s.thrust_min_n);
        const double half = 0.5 * (s->s.thrust_max_n - s->s.thrust_min_n);
        for (int i = 0; i < s->n; ++i) {
            const double* b = base + i * NV;
            double* o = out + i * NV;
            for (int j = 0; j < NU; ++j) { /* (u', mu) are all rewritten by complete_stage */
                double d_old = b[j] - ubar, d_new = d_old + scale * delta[i * NU + j];
                /* fraction to the boundary: an explicit step may close at most 90 % of the gap */
                double lim = fabs(d_old) + 0.9 * (half - fabs(d_old));
                if (damp && fabs(d_new) > lim) d_new = d_new > 0.0 ? lim : -lim;
                o[j] = ubar + d_new;
            }
            complete_stage(s, o);
        }
    } else {
        for (int i = 0; i < s->dim; ++i) out[i] = base[i] + scale * delta[i];
    }
}

/* The rows of F_u that GMRES drives: H_u only when (u', mu) are eliminated. */
static void gather(const ftc_nmpc* s, const double* full, double* g) {
    if (s->s.eliminate_dummy) {
        for (int i = 0; i < s->n; ++i)
            for (int j = 0; j < NU; ++j) g[i * NU + j] = full[i * NV + j];
    } else {
        memcpy(g, full, sizeof(double) * (size_t)s->dim);
    }
}

/* ------------------------------------------------------------------ recursions */

/* Length of stage i of the horizon T: uniform T / N, or, with a hold longer than T / N
 * (and shorter than half the horizon), the hold first and the rest of T spread evenly. */
static inline double stage_s(const ftc_nmpc* s, double T, int i) {
    const double hold = s->hold_s;
    if (hold * s->n > T && hold < 0.5 * T) return i == 0 ? hold : (T - hold) / (s->n - 1);
    return T / s->n;
}

/* Residuals of the current (U, X, L) at horizon T, state x0, parameters P. */
FTC_FLATTEN static void residual(ftc_nmpc* s, double T, const double* x0, const double* P, const double* U, const double* X,
                     const double* L, double* Fu, double* Fx, double* Fl) {
    const int n = s->n;
    double xdot[NX], hx[NX];
    for (int i = 0; i < n; ++i) {
        const double* xi = i == 0 ? x0 : X + (i - 1) * NX;
        const double dtau = stage_s(s, T, i);
        eval_f(s, xi, U + i * NV, P + i * NP, xdot);
        for (int j = 0; j < NX; ++j) Fx[i * NX + j] = xi[j] + dtau * xdot[j] - X[i * NX + j];
        eval_hxu(s, xi, U + i * NV, L + i * NX, P + i * NP, hx, Fu + i * NV);
        if (i > 0)
            for (int j = 0; j < NX; ++j) Fl[(i - 1) * NX + j] = L[i * NX + j] + dtau * hx[j] - L[(i - 1) * NX + j];
    }
    eval_phix(s, X + (n - 1) * NX, P + n * NP, hx);
    for (int j = 0; j < NX; ++j) Fl[(n - 1) * NX + j] = hx[j] - L[(n - 1) * NX + j];
}

/* out = from + dtau * rate - r (r NULL: zero) over one stage's NX values; out overlaps none of
 * the others (restrict: so it vectorises). The same operations in the same order as the two
 * loops it replaces, so the same values. */
static inline void next_stage(double* restrict out, const double* restrict from, double dtau, const double* restrict rate,
                              const double* restrict r) {
    if (r)
        for (int j = 0; j < NX; ++j) out[j] = (from[j] + dtau * rate[j]) - r[j];
    else
        for (int j = 0; j < NX; ++j) out[j] = from[j] + dtau * rate[j];
}

/* States and costates that give residuals rx, rl (NULL: zero) for inputs U, and F_u there. */
FTC_FLATTEN static void rollout(ftc_nmpc* s, double T, const double* x0, const double* P, const double* U, const double* rx,
                    const double* rl, double* X, double* L, double* Fu) {
    const int n = s->n;
    double xdot[NX], hx[NX];
    for (int i = 0; i < n; ++i) {
        const double* xi = i == 0 ? x0 : X + (i - 1) * NX;
        const double dtau = stage_s(s, T, i);
        if (s->s.eliminate_dummy)
            eval_forward(s, xi, U + i * NV, P + i * NP, xdot, s->Aux + (size_t)i * FTC_NAUX);
        else
            eval_f(s, xi, U + i * NV, P + i * NP, xdot);
        next_stage(X + i * NX, xi, dtau, xdot, rx ? rx + i * NX : NULL);
    }
    double* ln = L + (n - 1) * NX;
    eval_phix(s, X + (n - 1) * NX, P + n * NP, ln);
    if (rl)
        for (int j = 0; j < NX; ++j) ln[j] -= rl[(n - 1) * NX + j];
    for (int i = n - 1; i >= 0; --i) {
        const double* xi = i == 0 ? x0 : X + (i - 1) * NX;
        if (s->s.eliminate_dummy) {
            /* H_u' and H_mu vanish with (u', mu) eliminated (complete_stage solves them) */
            eval_backward(s, s->Aux + (size_t)i * FTC_NAUX, xi, U + i * NV, L + i * NX, P + i * NP, hx, Fu + i * NV);
            for (int j = NU; j < NV; ++j) Fu[i * NV + j] = 0.0;
        } else {
            eval_hxu(s, xi, U + i * NV, L + i * NX, P + i * NP, hx, Fu + i * NV);
        }
        if (i > 0) /* lambda_i = lambda_{i+1} + dtau_i H_x(stage i) */
            next_stage(L + (i - 1) * NX, L + i * NX, stage_s(s, T, i), hx, rl ? rl + (i - 1) * NX : NULL);
    }
}

/* ------------------------------------------------------------------ GMRES */

/* Context of the operator A v = [F_u(rollout at U + h v) - Fu1] / h. */
typedef struct {
    double T;
    const double* x0;
    const double* P;
    const double* rx;
    const double* rl;
} op_ctx;

static void apply_op(ftc_nmpc* s, const op_ctx* c, const double* v, double* out) {
    const int gdim = s->gdim;
    /* the difference step along v is fd_step / ||v||: each probe moves U by fd_step, as
     * Jacobian-free Newton-Krylov methods do. A fixed step moves it by fd_step ||v||: GMRES's first
     * product, at the previous solution rate (||v|| ~ 500 in a noisy hover), then carries a
     * truncation error, and preconditioned products (||v|| ~ 0.2) a rounding error, that the
     * residual GMRES estimates does not show: with the Riccati preconditioner, 1e-3 true against
     * 5e-6 estimated, and updates rejected in a noisy hover. */
    const double nv = norm(v, gdim);
    const double h = nv > 0.0 ? s->s.fd_step / nv : s->s.fd_step;
    step_solution(s, s->U, v, h, 0, s->Ut);
    rollout(s, c->T, c->x0, c->P, s->Ut, c->rx, c->rl, s->Xr, s->Lr, s->Fut);
    gather(s, s->Fut, s->Fg);
    for (int i = 0; i < gdim; ++i) out[i] = (s->Fg[i] - s->Fu1g[i]) / h;
}

static void precondition(ftc_nmpc* s, double T, const double* in, double* out); /* the right preconditioner, below */

/* Solve A x = b (b in s->b) into x; returns iterations, sets *rel_res. From the initial guess in x
 * if ``warm``, else from x = 0 without the product A x (a rollout). atol: absolute residual that also
 * ends the solve (in the units of b). */
static int gmres(ftc_nmpc* s, const op_ctx* c, double* x, int warm, double atol, double* rel_res) {
    const int dim = s->gdim, kmax = s->s.gmres_max_iterations;
    double* V = s->V;
    double* H = s->Hm; /* (kmax+1) x kmax, column k at H + k*(kmax+1) */
    if (warm) {
        apply_op(s, c, x, s->r);
        for (int i = 0; i < dim; ++i) s->r[i] = s->b[i] - s->r[i];
    } else {
        memset(x, 0, sizeof(double) * (size_t)dim);
        memcpy(s->r, s->b, sizeof(double) * (size_t)dim);
    }
    double bnorm = norm(s->b, dim);
    double beta = norm(s->r, dim);
    *rel_res = bnorm > 0.0 ? beta / bnorm : 0.0;
    if (!(beta > atol) || !isfinite(beta)) return 0;
    for (int i = 0; i < dim; ++i) V[i] = s->r[i] / beta;
    memset(s->g, 0, sizeof(double) * (size_t)(kmax + 1));
    s->g[0] = beta;
    int k = 0;
    for (; k < kmax; ++k) {
        double* vk1 = V + (k + 1) * dim;
        double* hk = H + k * (kmax + 1);
        precondition(s, c->T, V + k * dim, s->z);
        apply_op(s, c, s->z, vk1);
        double hjk = dot(vk1, V, dim);
        for (int j = 0; j < k; ++j) { /* modified Gram-Schmidt */
            hk[j] = hjk;
            hjk = updated_dot(vk1, hjk, V + j * dim, V + (j + 1) * dim, dim);
        }
        hk[k] = hjk;
        subtract_scaled(vk1, hjk, V + k * dim, dim);
        double hn = norm(vk1, dim);
        hk[k + 1] = hn;
        if (hn > 0.0)
            for (int i = 0; i < dim; ++i) vk1[i] /= hn;
        for (int j = 0; j < k; ++j) { /* previous Givens rotations */
            double a = hk[j], bb = hk[j + 1];
            hk[j] = s->cs[j] * a + s->sn[j] * bb;
            hk[j + 1] = -s->sn[j] * a + s->cs[j] * bb;
        }
        double den = hypot(hk[k], hk[k + 1]);
        if (den > 0.0) {
            s->cs[k] = hk[k] / den;
            s->sn[k] = hk[k + 1] / den;
        } else {
            s->cs[k] = 1.0;
            s->sn[k] = 0.0;
        }
        hk[k] = den;
        hk[k + 1] = 0.0;
        s->g[k + 1] = -s->sn[k] * s->g[k];
        s->g[k] = s->cs[k] * s->g[k];
        *rel_res = bnorm > 0.0 ? fabs(s->g[k + 1]) / bnorm : 0.0;
        if (hn == 0.0 || *rel_res <= s->s.gmres_tolerance || fabs(s->g[k + 1]) <= atol) {
            ++k;
            break;
        }
    }
    /* back substitution H y = g on the k x k triangle */
    for (int i = k - 1; i >= 0; --i) {
        double acc = s->g[i];
        for (int j = i + 1; j < k; ++j) acc -= H[j * (kmax + 1) + i] * s->y[j];
        double d = H[i * (kmax + 1) + i];
        s->y[i] = d != 0.0 ? acc / d : 0.0;
    }
    memset(s->z, 0, sizeof(double) * (size_t)dim);
    for (int j = 0; j < k; ++j) add_scaled(s->z, s->y[j], V + j * dim, dim);
    precondition(s, c->T, s->z, s->r);
    for (int i = 0; i < dim; ++i) x[i] += s->r[i];
    return k;
}

/* ------------------------------------------------------------------ continuation */

/* Diagonal of dH_u/du that the stage alone determines: 2 r + the curvature r' R^2 / u'^3
 * of the eliminated dummy term. It grows without bound as a thrust nears a bound, and
 * it is there that GMRES needs the scaling. Identity for the 12-per-stage form. */
static void update_diagonal(ftc_nmpc* s) {
    if (!s->s.eliminate_dummy) {
        for (int i = 0; i < s->gdim; ++i) s->Minv[i] = 1.0;
        return;
    }
    static const double r_dummy[NU] = FTC_DUMMY_WEIGHTS;
    static const double r_thrust[NU] = FTC_THRUST_WEIGHTS;
    const double half = 0.5 * (s->s.thrust_max_n - s->s.thrust_min_n);
    for (int i = 0; i < s->n; ++i)
        for (int j = 0; j < NU; ++j) {
            const double ud = s->U[i * NV + NU + j];
            s->Minv[i * NU + j] = 1.0 / (2.0 * r_thrust[j] + r_dummy[j] * half * half / (ud * ud * ud));
        }
}

/* The Riccati (Gauss-Newton) preconditioner. With (u', mu) eliminated, F_u of stage i is
 * (1 / dt_i) dJ/du_i of the discretised cost J = sum_i dt_i L_i + phi, so the operator GMRES
 * solves is A = diag(1 / dt) d2J/dU2. Its Gauss-Newton part, the curvature that reaches the
 * inputs through the linearised dynamics x_{k+1} = A_k x_k + B_k u_k (A_k = I + dt_k f_x,
 * B_k = dt_k f_u),
 *
 *   d2J/dU2 ~ blkdiag(dt_i R_i) + Gbar^T blkdiag(dt_k L_xx,k ..., phi_xx) Gbar,   Gbar = dX/dU,
 *
 * (R_i: the diagonal of the stage's own curvature, as the diagonal preconditioner) is the
 * Hessian of a linear-quadratic problem whose Riccati recursion factorises it in O(N NX^3) and
 * solves with it in O(N NX^2). What it leaves out (the costates times the dynamics' second
 * derivatives) is small here: ~1e-5 of A in the closed loop of benchmarks/nmpc.py, where GMRES
 * then converges in 1-2 iterations instead of 6-19 (the terminal and tracking weights put ~13
 * eigenvalues of the diagonally scaled A at 1e3-2e4 and GMRES needs an iteration for each).
 * A factorisation that fails (S not positive definite, a value not finite) leaves the diagonal. */
#define IDX(r, c, rows) ((r) + (c) * (rows))

/* S^-1 of a symmetric 4 x 4 S by Cholesky; 0 when S is not positive definite */
static int spd_inverse4(const double* S, double* Si) {
    double l[NU][NU] = {{0.0}};
    for (int j = 0; j < NU; ++j) {
        double d = S[IDX(j, j, NU)];
        for (int k = 0; k < j; ++k) d -= l[j][k] * l[j][k];
        if (!(d > 0.0)) return 0;
        l[j][j] = sqrt(d);
        for (int i = j + 1; i < NU; ++i) {
            double v = S[IDX(i, j, NU)];
            for (int k = 0; k < j; ++k) v -= l[i][k] * l[j][k];
            l[i][j] = v / l[j][j];
        }
    }
    for (int c = 0; c < NU; ++c) { /* column c of S^-1: L L^T x = e_c */
        double y[NU], x[NU];
        for (int i = 0; i < NU; ++i) {
            double v = i == c ? 1.0 : 0.0;
            for (int k = 0; k < i; ++k) v -= l[i][k] * y[k];
            y[i] = v / l[i][i];
        }
        for (int i = NU - 1; i >= 0; --i) {
            double v = y[i];
            for (int k = i + 1; k < NU; ++k) v -= l[k][i] * x[k];
            x[i] = v / l[i][i];
        }
        for (int i = 0; i < NU; ++i) Si[IDX(i, c, NU)] = x[i];
    }
    return 1;
}

/* Factorise about the trajectory x0, X (the states of U at horizon T, parameters P); needs Minv.
 * A_k = I + dt f_x and B_k = dt f_u are kept as their structural nonzeros (dt f_x: FTC_FX_NNZ of
 * NX^2, dt f_u: FTC_FU_NNZ of NX NU), and each product with them is the generated straight-line
 * code of its pattern (ftc_nmpc_dims.h). */
static void riccati_factor(ftc_nmpc* s, double T, const double* x0, const double* P, const double* X) {
    const int n = s->n;
    double Pm[NX * NX], W[NX * NX], fx[NX * NX], fu[NX * NU], PA[NX * NX], Pn[NX * NX], GT[NX * NU], S[NU * NU];
    s->riccati_ready = 0;
    eval_phixx(s, X + (n - 1) * NX, P + n * NP, Pm);
    for (int k = n - 1; k >= 0; --k) {
        const double dt = stage_s(s, T, k);
        const double* xk = k == 0 ? x0 : X + (k - 1) * NX;
        double* a = s->RA + (size_t)k * FTC_FX_NNZ;
        double* b = s->RB + (size_t)k * FTC_FU_NNZ;
        double* PB = s->RPB + (size_t)k * NX * NU;
        double* Si = s->RSi + (size_t)k * NU * NU;
        double* K = s->RK + (size_t)k * NU * NX;
        eval_lin(s, xk, s->U + k * NV, P + k * NP, fx, fu, W);
        FTC_FX_GATHER(a, fx, dt);
        FTC_FU_GATHER(b, fu, dt);
        memset(PB, 0, sizeof(double) * NX * NU);
        FTC_FU_RIGHT(PB, b, Pm); /* P B */
        memset(S, 0, sizeof S);
        for (int j = 0; j < NU; ++j) { /* S = dt R + B^T P B */
            S[IDX(j, j, NU)] = dt / s->Minv[k * NU + j];
            FTC_FU_TMV(S + j * NU, b, PB + j * NX);
        }
        if (!spd_inverse4(S, Si)) return;
        memcpy(GT, PB, sizeof GT); /* G^T = A^T P B = P B + (dt f_x)^T P B */
        for (int j = 0; j < NU; ++j) FTC_FX_TMV(GT + j * NX, a, PB + j * NX);
        for (int c = 0; c < NX; ++c) /* K = S^-1 G */
            for (int i = 0; i < NU; ++i) {
                double v = 0.0;
                for (int j = 0; j < NU; ++j) v += Si[IDX(i, j, NU)] * GT[IDX(c, j, NX)];
                K[IDX(i, c, NU)] = v;
            }
        if (k == 0) break; /* x_0 is measured: P_0 is not needed */
        memcpy(PA, Pm, sizeof PA);
        FTC_FX_RIGHT(PA, a, Pm); /* P A = P + P (dt f_x) */
        memcpy(Pn, PA, sizeof Pn);
        FTC_FX_LEFT_T(Pn, a, PA); /* A^T P A = P A + (dt f_x)^T P A */
        for (int c = 0; c < NX; ++c) /* P_k = dt L_xx + A^T P A - G^T K, symmetrised */
            for (int r = 0; r <= c; ++r) {
                double v = 0.5 * (Pn[IDX(r, c, NX)] + Pn[IDX(c, r, NX)]) + 0.5 * dt * (W[IDX(r, c, NX)] + W[IDX(c, r, NX)]);
                for (int j = 0; j < NU; ++j) v -= GT[IDX(r, j, NX)] * K[IDX(j, c, NU)];
                Pm[IDX(r, c, NX)] = Pm[IDX(c, r, NX)] = v;
            }
    }
    s->riccati_ready = all_finite(s->RK, n * NU * NX) && all_finite(s->RPB, n * NX * NU) && all_finite(s->RSi, n * NU * NU);
}

/* out = M in, the right preconditioner (GMRES space, n * NU): M = (d2J/dU2)_GN^-1 diag(dt) by the
 * factorisation's backward and forward sweeps, or the diagonal Minv without one. */
static void precondition(ftc_nmpc* s, double T, const double* in, double* out) {
    const int n = s->n;
    if (!s->riccati_ready) {
        for (int i = 0; i < s->gdim; ++i) out[i] = s->Minv[i] * in[i];
        return;
    }
    double p[NX] = {0.0}, q[NX], dx[NX] = {0.0}, dxn[NX];
    for (int k = n - 1; k >= 0; --k) { /* feed-forward kf_k = S^-1 (dt w_k - B^T p), p_k = A^T (p + P B kf) */
        const double dt = stage_s(s, T, k);
        const double* a = s->RA + (size_t)k * FTC_FX_NNZ;
        const double* b = s->RB + (size_t)k * FTC_FU_NNZ;
        const double* PB = s->RPB + (size_t)k * NX * NU;
        const double* Si = s->RSi + (size_t)k * NU * NU;
        double e[NU];
        for (int j = 0; j < NU; ++j) e[j] = dt * in[k * NU + j];
        FTC_FU_TMV_SUB(e, b, p);
        double* kf = out + k * NU; /* the feed-forward part; the feedback is added going forward */
        for (int i = 0; i < NU; ++i) {
            double v = 0.0;
            for (int j = 0; j < NU; ++j) v += Si[IDX(i, j, NU)] * e[j];
            kf[i] = v;
        }
        for (int r = 0; r < NX; ++r) {
            double v = p[r];
            for (int j = 0; j < NU; ++j) v += PB[IDX(r, j, NX)] * kf[j];
            q[r] = v;
        }
        memcpy(p, q, sizeof p);
        FTC_FX_TMV(p, a, q);
    }
    for (int k = 0; k < n; ++k) { /* du_k = kf_k - K_k dx_k, dx_{k+1} = A_k dx_k + B_k du_k */
        const double* a = s->RA + (size_t)k * FTC_FX_NNZ;
        const double* b = s->RB + (size_t)k * FTC_FU_NNZ;
        const double* K = s->RK + (size_t)k * NU * NX;
        double* du = out + k * NU;
        for (int i = 0; i < NU; ++i) {
            double v = du[i];
            for (int c = 0; c < NX; ++c) v -= K[IDX(i, c, NU)] * dx[c];
            du[i] = v;
        }
        if (k == n - 1) break;
        memcpy(dxn, dx, sizeof dxn);
        FTC_FX_MV(dxn, a, dx);
        FTC_FU_MV(dxn, b, du);
        memcpy(dx, dxn, sizeof dx);
    }
}

/* A factorisation is kept while the continuation's GMRES converges in at most this many
 * iterations with it, for at most RICCATI_MAX_AGE steps: it costs about a dozen rollouts, and one made a
 * few tens of milliseconds earlier still preconditions nearly as well (2-3 iterations instead of
 * 1-2); a fault's new m_hat or a horizon grown since make GMRES slower, and the next step refactors. */
#define RICCATI_KEEP_ITERATIONS 5
#define RICCATI_MAX_AGE 40

/* The preconditioner of a continuation step's GMRES, about the trajectory x0, X of U (horizon T,
 * parameters P): the diagonal, and the Riccati factorisation when it is on and the kept one has aged. */
static void update_preconditioner(ftc_nmpc* s, double T, const double* x0, const double* P, const double* X) {
    update_diagonal(s);
    if (!s->RA) return;
    if (s->riccati_ready && s->riccati_iterations <= RICCATI_KEEP_ITERATIONS && s->riccati_age < RICCATI_MAX_AGE) {
        ++s->riccati_age;
        return;
    }
    riccati_factor(s, T, x0, P, X);
    s->riccati_age = 0;
}

/* The equalities C = 0 and dH/du' = -r' + 2 mu u' = 0 are solved by (u', mu) and by
 * (-u', -mu) alike; the -r' u' term makes u' > 0, mu > 0 the minimum. Near an active bound
 * u' -> 0 and mu = r' / (2 u') grows, and an explicit continuation step can cross u' = 0
 * onto the maximising branch, from which it does not return. Reflect such a stage back:
 * u' -> |u'| (C unchanged) and mu from dH/du' = 0. */
static void keep_dummy_branch(ftc_nmpc* s) {
    static const double r_dummy[NU] = FTC_DUMMY_WEIGHTS;
    const double floor_ud = 1e-6 * 0.5 * (s->s.thrust_max_n - s->s.thrust_min_n);
    for (int i = 0; i < s->n; ++i) {
        double* v = s->U + i * NV;
        for (int j = 0; j < NU; ++j) {
            double* ud = v + NU + j;
            double* mu = v + 2 * NU + j;
            if (*ud < floor_ud || *mu <= 0.0) {
                *ud = fabs(*ud) > floor_ud ? fabs(*ud) : floor_ud;
                *mu = r_dummy[j] / (2.0 * *ud);
            }
        }
    }
}

/* One continuation step from tau to tau + dt at state xs moving at xsdot, parameters
 * Pa at tau and Pb at tau + h. Returns the GMRES iterations. */
static int continuation_step(ftc_nmpc* s, double tau, const double* xs, const double* xsdot, double dt, double* rel_res) {
    const int nxa = s->n * NX;
    const double h = s->s.fd_step, zeta = s->s.stabilization_per_s;
    const double T = horizon(s, tau), Th = horizon(s, tau + h);
    double x1[NX];
    for (int j = 0; j < NX; ++j) x1[j] = xs[j] + h * xsdot[j];
    op_ctx c = {Th, x1, s->Pb, NULL, NULL};

    if (s->s.multiple_shooting) {
        /* the first step of an update starts where the last report evaluated F */
        if (!s->residual_valid) residual(s, T, xs, s->Pa, s->U, s->X, s->L, s->Fu, s->Fx, s->Fl);
        s->residual_valid = 0;
        for (int i = 0; i < nxa; ++i) {
            s->Fx[i] *= 1.0 - h * zeta;
            s->Fl[i] *= 1.0 - h * zeta;
        }
        c.rx = s->Fx;
        c.rl = s->Fl;
    } else {
        rollout(s, T, xs, s->Pa, s->U, NULL, NULL, s->X, s->L, s->Fu);
        s->residual_valid = 0;
    }
    rollout(s, Th, x1, s->Pb, s->U, c.rx, c.rl, s->Xr, s->Lr, s->Fu1);
    gather(s, s->Fu1, s->Fu1g);
    gather(s, s->Fu, s->Fg);
    for (int i = 0; i < s->gdim; ++i) s->b[i] = ((1.0 - h * zeta) * s->Fg[i] - s->Fu1g[i]) / h;

    update_preconditioner(s, Th, x1, s->Pb, s->Xr); /* about the rollout of Fu1, whose operator GMRES inverts */
    /* From the last step's rate, whose residual costs a rollout. From zero the noisy hover took
     * fewer instructions (965 k -> 873 k per update, benchmarks/cycle_cost.py), but where the
     * solution moves steadily the rate is a good start: from zero, Fig. 4's second fault under a
     * twelfth of the cycle budget (benchmarks/pi_budget.py) lost 13 updates and flew 45.9 mm off
     * in one flight of each of two runs, where from the rate no flight of either lost one (1.9 mm);
     * and the diagonal preconditioner took 12 iterations instead of 9 (benchmarks/nmpc_equal_work.py). */
    int it = gmres(s, &c, s->Udot, 1, s->s.gmres_absolute_tolerance, rel_res);
    s->riccati_iterations = it;

    if (s->s.multiple_shooting) {
        /* X, L at tau + h that keep their residuals decaying, with U + h Udot */
        step_solution(s, s->U, s->Udot, h, 0, s->Ut);
        rollout(s, Th, x1, s->Pb, s->Ut, c.rx, c.rl, s->Xr, s->Lr, s->Fut);
        for (int i = 0; i < nxa; ++i) {
            s->X[i] += dt * (s->Xr[i] - s->X[i]) / h;
            s->L[i] += dt * (s->Lr[i] - s->L[i]) / h;
        }
    }
    step_solution(s, s->U, s->Udot, dt, 1, s->U);
    if (!s->s.eliminate_dummy) keep_dummy_branch(s);
    return it;
}

/* ------------------------------------------------------------------ dense Newton (12 x 12) */

static int lu_solve(double* A, double* b, int n) {
    /* Gaussian elimination with partial pivoting, A row-major n x n, b overwritten by x. */
    for (int k = 0; k < n; ++k) {
        int piv = k;
        for (int i = k + 1; i < n; ++i)
            if (fabs(A[i * n + k]) > fabs(A[piv * n + k])) piv = i;
        if (A[piv * n + k] == 0.0) return -1;
        if (piv != k) {
            for (int j = 0; j < n; ++j) {
                double t = A[k * n + j]; A[k * n + j] = A[piv * n + j]; A[piv * n + j] = t;
            }
            double t = b[k]; b[k] = b[piv]; b[piv] = t;
        }
        for (int i = k + 1; i < n; ++i) {
            double f = A[i * n + k] / A[k * n + k];
            for (int j = k; j < n; ++j) A[i * n + j] -= f * A[k * n + j];
            b[i] -= f * b[k];
        }
    }
    for (int i = n - 1; i >= 0; --i) {
        double acc = b[i];
        for (int j = i + 1; j < n; ++j) acc -= A[i * n + j] * b[j];
        b[i] = acc / A[i * n + i];
    }
    return 0;
}

/* Zero-horizon optimality H_v(x0, v, phi_x(x0)) = 0 by damped Newton; v in/out. */
static double stage_newton(ftc_nmpc* s, const double* x0, const double* p, double* v) {
    double hv[NV], jac[NV * NV], a[NV * NV], step[NV], trial[NV], hv_t[NV];
    eval_hv0(s, x0, v, p, hv, NULL);
    double fn = norm(hv, NV);
    for (int it = 0; it < s->s.newton_iterations && fn > s->s.newton_tolerance; ++it) {
        eval_hv0(s, x0, v, p, hv, jac);
        /* casadi stores dense matrices column-major: transpose into row-major */
        for (int i = 0; i < NV; ++i)
            for (int j = 0; j < NV; ++j) a[i * NV + j] = jac[j * NV + i];
        for (int i = 0; i < NV; ++i) step[i] = -hv[i];
        if (lu_solve(a, step, NV) != 0) break;
        double alpha = 1.0, fn_t = fn;
        for (int ls = 0; ls < 30; ++ls, alpha *= 0.5) {
            for (int i = 0; i < NV; ++i) trial[i] = v[i] + alpha * step[i];
            eval_hv0(s, x0, trial, p, hv_t, NULL);
            fn_t = norm(hv_t, NV);
            if (isfinite(fn_t) && fn_t < (1.0 - 1e-4 * alpha) * fn) break;
        }
        if (!(fn_t < fn)) break;
        memcpy(v, trial, sizeof trial);
        fn = fn_t;
    }
    return fn;
}

/* Newton-GMRES on the whole horizon: F_u(rollout(U)) = 0 at horizon T (single shooting form). */
static double horizon_newton(ftc_nmpc* s, double T, const double* x0, int iterations, double tol, int* total_it) {
    const int dim = s->dim;
    double rel;
    rollout(s, T, x0, s->Pa, s->U, NULL, NULL, s->X, s->L, s->Fu1);
    double fn = norm(s->Fu1, dim);
    op_ctx c = {T, x0, s->Pa, NULL, NULL};
    for (int it = 0; it < iterations && fn > tol; ++it) {
        if (out_of_time(s, &s->newton_s)) break;
        const double start = started_s(s);
        gather(s, s->Fu1, s->Fu1g);
        for (int i = 0; i < s->gdim; ++i) s->b[i] = -s->Fu1g[i];
        /* Newton from a solution that was rejected or is new: the diagonal. Riccati-preconditioned
         * Newton corrections lost a weak adjacent pair (tests/test_rotor_loss.py) that the
         * diagonal's corrections fly; the next continuation step factorises afresh. */
        update_diagonal(s);
        s->riccati_ready = 0;
        /* b = -F here: stop at a tenth of the Newton tolerance, not at the dF/dt floor */
        *total_it += gmres(s, &c, s->Udot, 0, 0.1 * tol, &rel);
        /* backtracking on ||F_u|| */
        double alpha = 1.0, fn_t = fn;
        for (int ls = 0; ls < 20; ++ls, alpha *= 0.5) {
            step_solution(s, s->U, s->Udot, alpha, 1, s->Ut);
            rollout(s, T, x0, s->Pa, s->Ut, NULL, NULL, s->Xr, s->Lr, s->Fut);
            fn_t = norm(s->Fut, dim);
            if (isfinite(fn_t) && fn_t < (1.0 - 1e-4 * alpha) * fn) break;
        }
        learn_duration(s, &s->newton_s, start);
        if (!(fn_t < fn)) break;
        memcpy(s->U, s->Ut, sizeof(double) * (size_t)dim);
        memcpy(s->Fu1, s->Fut, sizeof(double) * (size_t)dim);
        fn = fn_t;
    }
    rollout(s, T, x0, s->Pa, s->U, NULL, NULL, s->X, s->L, s->Fu1);
    memset(s->Udot, 0, sizeof(double) * (size_t)dim);
    return fn;
}

/* ------------------------------------------------------------------ reporting */

static void report(ftc_nmpc* s, double t, const double* x, double* u_out, double* info) {
    const int dim = s->dim, nxa = s->n * NX;
    const double T = horizon(s, t);
    residual(s, T, x, s->P1, s->U, s->X, s->L, s->Fu, s->Fx, s->Fl);
    s->residual_valid = 1;
    double fu = norm(s->Fu, dim), fx = norm(s->Fx, nxa), fl = norm(s->Fl, nxa);
    double c2 = 0.0;
    for (int i = 0; i < s->n; ++i)
        for (int j = 0; j < NU; ++j) c2 += s->Fu[i * NV + 2 * NU + j] * s->Fu[i * NV + 2 * NU + j];
    info[FTC_INFO_RESIDUAL] = sqrt(fu * fu + fx * fx + fl * fl);
    info[FTC_INFO_RESIDUAL_U] = fu;
    info[FTC_INFO_RESIDUAL_X] = fx;
    info[FTC_INFO_RESIDUAL_L] = fl;
    info[FTC_INFO_CONSTRAINT] = sqrt(c2);
    info[FTC_INFO_HORIZON_S] = T;
    for (int j = 0; j < NU; ++j) {
        double uj = s->U[j];
        if (uj < s->s.thrust_min_n) uj = s->s.thrust_min_n;
        if (uj > s->s.thrust_max_n) uj = s->s.thrust_max_n;
        u_out[j] = uj;
    }
}

static int solution_finite(const ftc_nmpc* s) {
    return all_finite(s->U, s->dim) && all_finite(s->X, s->n * NX) && all_finite(s->L, s->n * NX);
}

/* U = v at every stage, X = x0, L = phi_x(x0) (terminal parameters). */
static void fill_constant(ftc_nmpc* s, const double* x0, const double* params, const double* v) {
    double lam[NX];
    eval_phix(s, x0, params + s->n * NP, lam);
    for (int i = 0; i < s->n; ++i) {
        memcpy(s->U + i * NV, v, sizeof(double) * NV);
        memcpy(s->X + i * NX, x0, sizeof(double) * NX);
        memcpy(s->L + i * NX, lam, sizeof lam);
    }
}

/* ------------------------------------------------------------------ public */

int ftc_nmpc_sizes(int* nx, int* nv, int* np) {
    *nx = NX;
    *nv = NV;
    *np = NP;
    return 0;
}

ftc_nmpc* ftc_nmpc_create(const ftc_nmpc_settings* settings) {
    if (settings->grid_points < 1 || settings->gmres_max_iterations < 1 || settings->steps_per_period < 1) return NULL;
    ftc_nmpc* s = (ftc_nmpc*)calloc(1, sizeof(ftc_nmpc));
    if (!s) return NULL;
    s->s = *settings;
    s->growth_per_s = settings->horizon_growth_per_s;
    s->T_start = settings->horizon_initial_s;
    const int n = settings->grid_points, kmax = settings->gmres_max_iterations;
    s->n = n;
    s->dim = n * NV;
    s->gdim = settings->eliminate_dummy ? n * NU : n * NV;
    const size_t dim = (size_t)s->dim, nxa = (size_t)n * NX, npa = (size_t)(n + 1) * NP;
    double** bufs[] = {&s->U, &s->Udot, &s->Fu, &s->Fu1, &s->Fut, &s->Ut, &s->b, &s->r, &s->Fu1g, &s->Fg, &s->Minv, &s->z, &s->Ub,
                        &s->Ug};
    for (size_t k = 0; k < sizeof bufs / sizeof bufs[0]; ++k) *bufs[k] = (double*)calloc(dim, sizeof(double));
    double** sbufs[] = {&s->X, &s->L, &s->Fx, &s->Fl, &s->Xr, &s->Lr, &s->Xb, &s->Lb};
    for (size_t k = 0; k < sizeof sbufs / sizeof sbufs[0]; ++k) *sbufs[k] = (double*)calloc(nxa, sizeof(double));
    double** pbufs[] = {&s->P0, &s->P1, &s->Pa, &s->Pb};
    for (size_t k = 0; k < sizeof pbufs / sizeof pbufs[0]; ++k) *pbufs[k] = (double*)calloc(npa, sizeof(double));
    if (settings->preconditioner == 1 && settings->eliminate_dummy) {
        s->RA = (double*)calloc((size_t)n * FTC_FX_NNZ, sizeof(double));
        s->RB = (double*)calloc((size_t)n * FTC_FU_NNZ, sizeof(double));
        s->RPB = (double*)calloc((size_t)n * NX * NU, sizeof(double));
        s->RSi = (double*)calloc((size_t)n * NU * NU, sizeof(double));
        s->RK = (double*)calloc((size_t)n * NU * NX, sizeof(double));
        if (!(s->RA && s->RB && s->RPB && s->RSi && s->RK)) {
            ftc_nmpc_destroy(s);
            return NULL;
        }
    }
    s->Aux = (double*)calloc((size_t)n * FTC_NAUX, sizeof(double));
    s->V = (double*)calloc((size_t)(kmax + 1) * dim, sizeof(double));
    s->Hm = (double*)calloc((size_t)(kmax + 1) * (size_t)kmax, sizeof(double));
    s->cs = (double*)calloc((size_t)kmax + 1, sizeof(double));
    s->sn = (double*)calloc((size_t)kmax + 1, sizeof(double));
    s->g = (double*)calloc((size_t)kmax + 1, sizeof(double));
    s->y = (double*)calloc((size_t)kmax + 1, sizeof(double));
    long long int sa = 0, sr = 0, si = 0, sw = 0, ma = 0, mr = 0, mi = 1, mw = 1;
    for (int k = 0; k < FN_COUNT; ++k) {
        fn_work(k, &sa, &sr, &si, &sw);
        if (sa > ma) ma = sa;
        if (sr > mr) mr = sr;
        if (si > mi) mi = si;
        if (sw > mw) mw = sw;
    }
    s->deadline_s = INFINITY;
    s->iw = (long long int*)calloc((size_t)mi, sizeof(long long int));
    s->w = (double*)calloc((size_t)mw, sizeof(double));
    int ok = ma <= 16 && mr <= 16 && s->iw && s->w && s->Aux && s->V && s->Hm && s->cs && s->sn && s->g && s->y;
    for (size_t k = 0; k < sizeof bufs / sizeof bufs[0]; ++k) ok = ok && *bufs[k];
    for (size_t k = 0; k < sizeof sbufs / sizeof sbufs[0]; ++k) ok = ok && *sbufs[k];
    for (size_t k = 0; k < sizeof pbufs / sizeof pbufs[0]; ++k) ok = ok && *pbufs[k];
    if (!ok) {
        ftc_nmpc_destroy(s);
        return NULL;
    }
    return s;
}

void ftc_nmpc_destroy(ftc_nmpc* s) {
    if (!s) return;
    double* all[] = {s->U, s->Udot, s->Fu, s->Fu1, s->Fut, s->Ut, s->b, s->r, s->Fu1g, s->Fg, s->Minv, s->z, s->X, s->L, s->Fx, s->Fl,
                     s->Xr, s->Lr, s->P0, s->P1, s->Pa, s->Pb, s->V, s->Hm, s->cs, s->sn, s->g, s->y, s->w,
                     s->Ub, s->Xb, s->Lb, s->Ug, s->RA, s->RB, s->RPB, s->RSi, s->RK, s->Aux};
    for (size_t k = 0; k < sizeof all / sizeof all[0]; ++k) free(all[k]);
    free(s->iw);
    free(s);
}

/* A solution within residual_bound at time t: keep it as the plan. */
static int accept(ftc_nmpc* s, double t) {
    memcpy(s->Ug, s->U, sizeof(double) * (size_t)s->dim);
    s->t_good = t;
    s->T_good = horizon(s, t);
    s->have_plan = 1;
    return FTC_OK;
}

/* Rejected, and the budget cut the work short: keep it as the next warm start. */
static int out_of_budget(double* info) {
    info[FTC_INFO_BUDGET_SPENT] = 1.0;
    return FTC_BUDGET;
}

static int reinitialise(ftc_nmpc* s, double t0, const double* x0, const double* params, double growth_per_s, double T_start,
                        double* u_out, double* info) {
    const int n = s->n;
    memset(info, 0, sizeof(double) * FTC_INFO_SIZE);
    s->t0 = t0;
    s->growth_per_s = growth_per_s;
    s->T_start = T_start;
    s->t_prev = t0;
    memcpy(s->x_prev, x0, sizeof(double) * NX);
    s->riccati_iterations = 0; /* nothing of an earlier flight is kept (the Newton below leaves no factorisation) */
    fill_params(s->P0, params, n + 1);
    fill_params(s->P1, params, n + 1);
    fill_params(s->Pa, params, n + 1);

    const double T = horizon(s, t0);
    /* Start, held constant over the horizon. T(t0) > 0: the thrust reference (the
     * equilibrium of the current m_hat), then Newton-GMRES on the whole horizon at T(t0).
     * T(t0) = 0: Ohtsuka's zero-horizon solution, the only one defined there.
     * The zero-horizon condition is not used as a start for T > 0, nor is a homotopy
     * through shorter horizons: both are myopic. At T = 0, u minimises L + phi_x^T f with
     * the input weight 2 r = 4.7 as its only curvature in u, against a gradient
     * phi_omega^T f_u = 2 s_7 omega l / J_xx = 9.7e3 omega (Tables I/II): |u - u_ref| ~
     * 2e3 N per rad/s, so the gyro noise of one sample (5 mrad/s) already puts it on the
     * thrust bounds; a 5 ms horizon is still bang-bang for a velocity reference that moves
     * (translation has 1/m, not l/J, of authority). Newton-GMRES does not leave a
     * saturated start (eliminated dummies: u' -> 0, curvature r' R^2 / u'^3 -> inf), while
     * from the reference it converges at T(t0) = 0.03 s in a few iterations: measured
     * ||F|| < 1e-8 for body rates up to 0.5 rad/s with or without a 1 m position offset. */
    double v[NV];
    stage_guess(s, params + FTC_P_THRUST, v);
    complete_stage(s, v); /* (u', mu) on the minimising branch for the reference thrusts */
    if (!(T > 0.0)) {
        stage_newton(s, x0, params, v);
        if (s->s.eliminate_dummy) complete_stage(s, v);
    }
    fill_constant(s, x0, params, v);
    memset(s->Udot, 0, sizeof(double) * (size_t)s->dim);
    int it = 0;
    if (T > 0.0) horizon_newton(s, T, x0, s->s.newton_iterations, s->s.newton_tolerance, &it);
    info[FTC_INFO_GMRES_ITERATIONS] = it;
    s->initialised = solution_finite(s);
    report(s, t0, x0, u_out, info);
    info[FTC_INFO_BUDGET_SPENT] = s->budget_spent;
    if (!s->initialised) return FTC_NONFINITE;
    if (info[FTC_INFO_RESIDUAL] <= s->s.residual_bound) return accept(s, t0);
    /* finite but not a solution (e.g. a start far from hover whose optimum is saturated):
     * usable as the next warm start, not as a command */
    return s->budget_spent ? out_of_budget(info) : FTC_DIVERGED;
}

/* A re-initialisation in flight: on the initial horizon T0, and if Newton ends above the bound there,
 * once more on horizon_restart_factor x T0. The body rates of a severe fault's onset make the optimum on
 * so short a horizon bang-bang: with a 30 ms motor lag in the model, Newton from the thrust reference
 * converges on 0.03 s up to about 0.5 rad/s and on 0.09 s up to 1.5 rad/s. */
static int restart(ftc_nmpc* s, double t0, const double* x0, const double* params, double* u_out, double* info) {
    int rc = reinitialise(s, t0, x0, params, s->s.horizon_regrowth_per_s, s->s.horizon_initial_s, u_out, info);
    const double longer = s->s.horizon_restart_factor * s->s.horizon_initial_s;
    if (rc == FTC_DIVERGED && longer > s->s.horizon_initial_s && longer < s->s.horizon_final_s && !s->budget_spent
        && !out_of_time(s, &s->newton_s))
        rc = reinitialise(s, t0, x0, params, s->s.horizon_regrowth_per_s, longer, u_out, info);
    return rc;
}

int ftc_nmpc_reset(ftc_nmpc* s, double t0, const double* x0, const double* params, int resumed, double* u_out, double* info) {
    start_clock(s);
    s->interval_s = 0.0; /* a new start: the interval is measured again (flights stay reproducible) */
    s->hold_s = 0.0;
    s->have_plan = 0;
    if (!resumed) return reinitialise(s, t0, x0, params, s->s.horizon_growth_per_s, s->s.horizon_initial_s, u_out, info);
    return restart(s, t0, x0, params, u_out, info);
}

int ftc_nmpc_newton(ftc_nmpc* s, double t, const double* x, int iterations, double tolerance, double* info) {
    double u[NU];
    memset(info, 0, sizeof(double) * FTC_INFO_SIZE);
    s->deadline_s = INFINITY; /* not a per-cycle call */
    fill_params(s->Pa, s->P1, s->n + 1);
    int it = 0;
    horizon_newton(s, horizon(s, t), x, iterations, tolerance, &it);
    info[FTC_INFO_GMRES_ITERATIONS] = it;
    report(s, t, x, u, info);
    s->residual_valid = 0; /* evaluated at (t, x), not at the previous update's point */
    return solution_finite(s) ? FTC_OK : FTC_NONFINITE;
}

/* Newton-GMRES on the whole horizon at (t, x) from the current solution, with this update's
 * parameters, and its figures into info; the GMRES iterations it took, or -1 if its solution is
 * not finite (info then untouched). */
static int newton_at(ftc_nmpc* s, double t, const double* x, int iterations, double* u_out, double* info) {
    int it = 0;
    fill_params(s->Pa, s->P1, s->n + 1);
    horizon_newton(s, horizon(s, t), x, iterations, s->s.newton_tolerance, &it);
    if (!solution_finite(s)) return -1;
    report(s, t, x, u_out, info);
    return it;
}

/* The safeguard of ftc_nmpc_update: the continuation result (not finite, or ||F|| above
 * residual_bound) is discarded. A continuation step is one linearised step of dF/dt =
 * -zeta F; far from the solution manifold (e.g. after a poor start) it can throw the
 * solution away in one period. Newton-GMRES from the previous solution at (t, x) then
 * converges on F itself; only if that fails too is the solver re-initialised at (t, x). */
static int recover(ftc_nmpc* s, double t, const double* x, const double* params, double* u_out, double* info) {
    const int n = s->n;
    const double gmres_it = info[FTC_INFO_GMRES_ITERATIONS], steps = info[FTC_INFO_STEPS];
    memcpy(s->U, s->Ub, sizeof(double) * (size_t)s->dim);
    memcpy(s->X, s->Xb, sizeof(double) * (size_t)n * NX);
    memcpy(s->L, s->Lb, sizeof(double) * (size_t)n * NX);
    memset(s->Udot, 0, sizeof(double) * (size_t)s->dim);
    if (s->s.corrector_iterations > 0 && solution_finite(s)) {
        const int it = newton_at(s, t, x, s->s.corrector_iterations, u_out, info);
        if (it >= 0) {
            info[FTC_INFO_GMRES_ITERATIONS] = gmres_it + it;
            info[FTC_INFO_STEPS] = steps;
            info[FTC_INFO_RECOVERY] = FTC_RECOVERY_CORRECTOR;
            if (all_finite(info, FTC_INFO_SIZE) && info[FTC_INFO_RESIDUAL] <= s->s.residual_bound) return accept(s, t);
            if (s->budget_spent) return out_of_budget(info);
        }
    }
    if (out_of_time(s, &s->newton_s)) { /* not even one Newton iteration of a re-initialisation fits */
        report(s, t, x, u_out, info);
        info[FTC_INFO_GMRES_ITERATIONS] = gmres_it;
        info[FTC_INFO_STEPS] = steps;
        info[FTC_INFO_RECOVERY] = FTC_RECOVERY_CORRECTOR;
        return out_of_budget(info);
    }
    int rc = restart(s, t, x, params, u_out, info);
    info[FTC_INFO_GMRES_ITERATIONS] += gmres_it;
    info[FTC_INFO_STEPS] = steps;
    info[FTC_INFO_RECOVERY] = FTC_RECOVERY_RESET;
    return rc;
}

/* The update's continuation from (t_prev, x_prev, P0) to (t_prev + elapsed, x, P1) in ``steps``
 * steps (fewer if the cycle budget runs out), the state and parameters ramped linearly. */
static void continue_over(ftc_nmpc* s, const double* x, double elapsed, int steps, int* total, int* done, double* rel) {
    const int npa = (s->n + 1) * NP;
    const double dt = elapsed / steps, h = s->s.fd_step;
    double xs[NX], xsdot[NX];
    for (int j = 0; j < NX; ++j) xsdot[j] = (x[j] - s->x_prev[j]) / elapsed;
    for (int k = 0; k < steps; ++k) {
        if (k > 0 && out_of_time(s, &s->step_s)) break;
        const double start = started_s(s);
        const double wa = (double)k / steps, wb = wa + h / elapsed;
        for (int j = 0; j < NX; ++j) xs[j] = s->x_prev[j] + wa * (x[j] - s->x_prev[j]);
        for (int i = 0; i < npa; ++i) {
            const double d = s->P1[i] - s->P0[i];
            s->Pa[i] = s->P0[i] + wa * d;
            s->Pb[i] = s->P0[i] + wb * d;
        }
        *total += continuation_step(s, s->t_prev + k * dt, xs, xsdot, dt, rel);
        learn_duration(s, &s->step_s, start);
        ++*done;
    }
}

int ftc_nmpc_update(ftc_nmpc* s, double t, const double* x, const double* params, double* u_out, double* info) {
    const int n = s->n;
    memset(info, 0, sizeof(double) * FTC_INFO_SIZE);
    if (!s->initialised) return FTC_NONFINITE;
    const double elapsed = t - s->t_prev;
    if (elapsed < 0.0) return FTC_BAD_TIME;
    start_clock(s);
    if (elapsed > s->s.max_gap_s) {
        int rc = restart(s, t, x, params, u_out, info);
        return rc == FTC_OK ? FTC_GAP : rc;
    }
    fill_params(s->P1, params, n + 1);
    if (s->s.hold_above_s > 0.0 && elapsed > 0.0) {
        /* slow telemetry (the mean interval decides): the next command is held about as long as
         * the mean interval, so the first stage lasts that. Not the last interval: with the sample
         * times jittered (+-1 ms at 100 Hz) that moves the grid by up to 2 ms every update, which
         * the continuation does not follow (100 Hz Fig. 4, four seeds: 16-18 mm after the second
         * fault with the last interval, 3.4-4.3 mm with the mean; 3.8-4.7 mm either way unjittered) */
        s->interval_s = s->interval_s > 0.0 ? 0.9 * s->interval_s + 0.1 * elapsed : elapsed;
        s->hold_s = s->interval_s > s->s.hold_above_s ? s->interval_s : 0.0;
    }
    int steps = s->s.steps_per_period;
    if (elapsed > 0.0 && s->s.nominal_step_s > 0.0) {
        int need = (int)ceil(elapsed / s->s.nominal_step_s - 1e-9);
        if (need > steps) steps = need;
    }
    int total = 0, done = 0;
    double rel = 0.0;
    memcpy(s->Ub, s->U, sizeof(double) * (size_t)s->dim);
    memcpy(s->Xb, s->X, sizeof(double) * (size_t)n * NX);
    memcpy(s->Lb, s->L, sizeof(double) * (size_t)n * NX);
    int finite = 1;
    if (elapsed > 0.0) {
        continue_over(s, x, elapsed, steps, &total, &done, &rel);
        finite = solution_finite(s);
        if (finite) report(s, t, x, u_out, info);
        if (s->s.refinement_steps > 1 && s->s.correction_residual > 0.0
            && !(finite && info[FTC_INFO_RESIDUAL] <= s->s.correction_residual) && !out_of_time(s, &s->step_s)) {
            /* The continuation lost the solution: a linearised step too long for how fast the optimum
             * moves (an emergency descent, where no equilibrium holds and the thrusts ride their
             * bounds, ||F|| jumped from ~10 to 1e4 in one update 29 times in 0.9 s). Repeated from the
             * previous solution in shorter steps, before Newton is asked to find its way back. Off
             * (refinement_steps 1) unless the caller turns it on: at a severe fault's onset with a motor
             * lag in the model the shorter steps end just under correction_residual, uncorrected, and
             * the drift they leave was lost later (fig4_lag30 unfiltered: 7 unsolved updates, none without). */
            memcpy(s->U, s->Ub, sizeof(double) * (size_t)s->dim);
            memcpy(s->X, s->Xb, sizeof(double) * (size_t)n * NX);
            memcpy(s->L, s->Lb, sizeof(double) * (size_t)n * NX);
            s->residual_valid = 0;
            done = 0;
            continue_over(s, x, elapsed, s->s.refinement_steps * steps, &total, &done, &rel);
            finite = solution_finite(s);
            if (finite) report(s, t, x, u_out, info);
            info[FTC_INFO_RECOVERY] = FTC_RECOVERY_REFINED;
        }
    } else if ((finite = solution_finite(s))) {
        report(s, t, x, u_out, info);
    }
    s->t_prev = t;
    memcpy(s->x_prev, x, sizeof(double) * NX);
    fill_params(s->P0, s->P1, n + 1);
    info[FTC_INFO_GMRES_ITERATIONS] = total;
    info[FTC_INFO_GMRES_RESIDUAL] = rel;
    info[FTC_INFO_STEPS] = done;
    if (finite) {
        if (s->s.correction_residual > 0.0 && info[FTC_INFO_RESIDUAL] > s->s.correction_residual && isfinite(info[FTC_INFO_RESIDUAL])
            && !out_of_time(s, &s->newton_s)) {
            /* The continuation drifts from the solution when the parameters move faster than one
             * linearised step follows: at a severe fault's onset m_hat and the thrust reference change
             * by 10-30 % per update and ||F|| grows by ~1.6x per update until the bound rejects it. A few
             * Newton iterations from the continuation's own result, where it is still close, bring it
             * back before that. Measured at the second fault of fig4_lag30 with the Riccati
             * preconditioner: ||F|| up to 50, then rejected and re-initialised at a short horizon 8
             * times (4.6 mm RMS in x); corrected above 25, never rejected (3.5 mm; both without the
             * parameters' low-pass, solver.yaml parameter_motor_lag_fraction). */
            const int it = newton_at(s, t, x, s->s.correction_iterations, u_out, info);
            if (it >= 0) {
                info[FTC_INFO_GMRES_ITERATIONS] = total + it;
                info[FTC_INFO_GMRES_RESIDUAL] = rel;
                info[FTC_INFO_STEPS] = done;
                info[FTC_INFO_RECOVERY] = FTC_RECOVERY_CORRECTED;
            }
        }
        info[FTC_INFO_BUDGET_SPENT] = s->budget_spent;
        if (solution_finite(s) && all_finite(info, FTC_INFO_SIZE) && info[FTC_INFO_RESIDUAL] <= s->s.residual_bound) return accept(s, t);
    }
    int rc = recover(s, t, x, params, u_out, info);
    info[FTC_INFO_BUDGET_SPENT] = s->budget_spent;
    return rc;
}

void ftc_nmpc_set_budget(ftc_nmpc* s, double budget_s) { s->s.cycle_budget_s = budget_s > 0.0 ? budget_s : 0.0; }

void ftc_nmpc_set_refinement(ftc_nmpc* s, int steps) { s->s.refinement_steps = steps > 1 ? steps : 1; }

int ftc_nmpc_plan(const ftc_nmpc* s, double t, double* u_out) {
    if (!s->have_plan) return -1;
    const double step = s->T_good / s->n;
    double k = step > 0.0 ? floor((t - s->t_good) / step) : 0.0;
    int past = 0;
    if (!(k >= 0.0)) k = 0.0;
    if (k > s->n - 1) {
        k = s->n - 1;
        past = 1;
    }
    const double* v = s->Ug + (int)k * NV;
    for (int j = 0; j < NU; ++j) u_out[j] = v[j] < s->s.thrust_min_n ? s->s.thrust_min_n : v[j] > s->s.thrust_max_n ? s->s.thrust_max_n : v[j];
    return past;
}

void ftc_nmpc_get_solution(const ftc_nmpc* s, double* U, double* X, double* L) {
    memcpy(U, s->U, sizeof(double) * (size_t)s->dim);
    memcpy(X, s->X, sizeof(double) * (size_t)s->n * NX);
    memcpy(L, s->L, sizeof(double) * (size_t)s->n * NX);
}

void ftc_nmpc_get_rate(const ftc_nmpc* s, double* Udot) { memcpy(Udot, s->Udot, sizeof(double) * (size_t)s->gdim); }

void ftc_nmpc_set_solution(ftc_nmpc* s, const double* U, const double* X, const double* L) {
    memcpy(s->U, U, sizeof(double) * (size_t)s->dim);
    memcpy(s->X, X, sizeof(double) * (size_t)s->n * NX);
    memcpy(s->L, L, sizeof(double) * (size_t)s->n * NX);
    memset(s->Udot, 0, sizeof(double) * (size_t)s->dim);
    s->residual_valid = 0;
    s->initialised = solution_finite(s);
}

void ftc_nmpc_residual(ftc_nmpc* s, double t, const double* x, const double* params, double* Fu, double* Fx, double* Fl) {
    residual(s, horizon(s, t), x, params, s->U, s->X, s->L, Fu, Fx, Fl);
}

/* ------------------------------------------------------------------ reference shaping */

void ftc_nmpc_shape(int n, double horizon_s, double omega, double tau_s, double dt, int reset, const double* x_meas,
                    double* state, const double* command, double* rows) {
    double* r = state;          /* position reference, m */
    double* rd = state + 3;     /* its rate, m/s */
    double* p = state + 6;      /* low-passed parameters */
    const double* cp = command + FTC_P_POS;
    const double* cv = command + FTC_P_VEL;
    if (reset) {
        memcpy(p, command, sizeof(double) * NP);
        for (int j = 0; j < 3; ++j) {
            r[j] = omega > 0.0 ? x_meas[j] : cp[j];
            rd[j] = omega > 0.0 ? x_meas[3 + j] : cv[j];
        }
    } else {
        const double a = tau_s > 0.0 ? 1.0 - exp(-dt / tau_s) : 1.0;
        for (int i = 0; i < NP; ++i) p[i] += a * (command[i] - p[i]);
        const double d = exp(-omega * dt);
        for (int j = 0; j < 3; ++j) {
            if (omega > 0.0) {
                double e0 = r[j] - cp[j], ed0 = rd[j] - cv[j], c = ed0 + omega * e0;
                r[j] = cp[j] + cv[j] * dt + (e0 + c * dt) * d;
                rd[j] = cv[j] + (ed0 - omega * c * dt) * d;
            } else {
                r[j] = cp[j];
                rd[j] = cv[j];
            }
        }
    }
    double e0[3], ed0[3], c[3];
    for (int j = 0; j < 3; ++j) {
        e0[j] = r[j] - cp[j];
        ed0[j] = rd[j] - cv[j];
        c[j] = ed0[j] + omega * e0[j];
    }
    for (int i = 0; i <= n; ++i) {
        double* row = rows + i * NP;
        memcpy(row, p, sizeof(double) * NP);
        const double tau = horizon_s * i / n, d = omega > 0.0 ? exp(-omega * tau) : 0.0;
        for (int j = 0; j < 3; ++j) {
            row[FTC_P_POS + j] = cp[j] + tau * cv[j] + (e0[j] + c[j] * tau) * d;
            row[FTC_P_VEL + j] = cv[j] + (ed0[j] - omega * c[j] * tau) * d;
        }
    }
}
