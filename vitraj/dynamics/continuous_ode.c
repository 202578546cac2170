/* The knot-aligned ODE sweeps of the continuous time base (hand-written runtime of
 * vitraj.dynamics.continuous_ode): simulation / projection, Riccati, LQ and tangent sweeps.
 *
 * Maths and conventions: docs/continuous.md. Every ODE is integrated by an embedded
 * Dormand-Prince 5(4) pair with error control, knot by knot: the steps land on every knot
 * t_0 < ... < t_n, where the piecewise-cubic data (interpolants of knot values) change
 * their polynomial piece, and the values are returned at the knots.
 *
 * Piecewise-cubic data: arrays c[n][4][m], value on [t_i, t_{i+1}] at s = t - t_i is
 * ((c0 s + c1) s + c2) s + c3. All arrays row-major.
 *
 * Return codes (info[4]): 0 ok; 1 singular KKT matrix; 2 non-finite values; 3 R(t) not
 * positive definite; 4 escape (|P| beyond the bound: a conjugate point); 5 too many
 * evaluations; 6 step size collapse. info = {nfev, nsteps, nrejected, t_fail, code,
 * max_err} where max_err is the largest accepted error norm (<= 1). */
#define _GNU_SOURCE  /* dladdr in native_runtime.h */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "native_runtime.h"

enum { VC_OK = 0, VC_SINGULAR = 1, VC_NONFINITE = 2, VC_NOTPD = 3, VC_ESCAPE = 4, VC_MAXFEV = 5,
       VC_STEPSIZE = 6 };

typedef int (*rhs_t)(void *ctx, long i, double s, const double *y, double *dy);

typedef struct {
    double rtol, atol;
    long max_fev, nfev, nstep, nrej;
    double h;        /* step proposal carried from knot to knot (> 0) */
    double max_err;  /* largest accepted error norm */
    double t_fail;
    int nbound;      /* the first nbound components of an accepted step must stay below bound */
    double bound;
} ode_t;

static void pc_eval(const double *c, long i, int m, double s, double *out)
{
    const double *ci = c + i * 4 * m;
    for (int j = 0; j < m; ++j)
        out[j] = ((ci[j] * s + ci[m + j]) * s + ci[2 * m + j]) * s + ci[3 * m + j];
}

static int all_finite(int n, const double *y)
{
    for (int j = 0; j < n; ++j)
        if (!isfinite(y[j])) return 0;
    return 1;
}

/* Dormand-Prince 5(4) tableau */
static const double C2 = 0.2, C3 = 0.3, C4 = 0.8, C5 = 8.0 / 9.0;
static const double A21 = 0.2;
static const double A31 = 3.0 / 40.0, A32 = 9.0 / 40.0;
static const double A41 = 44.0 / 45.0, A42 = -56.0 / 15.0, A43 = 32.0 / 9.0;
static const double A51 = 19372.0 / 6561.0, A52 = -25360.0 / 2187.0, A53 = 64448.0 / 6561.0,
                    A54 = -212.0 / 729.0;
static const double A61 = 9017.0 / 3168.0, A62 = -355.0 / 33.0, A63 = 46732.0 / 5247.0,
                    A64 = 49.0 / 176.0, A65 = -5103.0 / 18656.0;
static const double B1 = 35.0 / 384.0, B3 = 500.0 / 1113.0, B4 = 125.0 / 192.0,
                    B5 = -2187.0 / 6784.0, B6 = 11.0 / 84.0;
static const double E1 = 71.0 / 57600.0, E3 = -71.0 / 16695.0, E4 = 71.0 / 1920.0,
                    E5 = -17253.0 / 339200.0, E6 = 22.0 / 525.0, E7 = -1.0 / 40.0;

/* Integrate y over one knot interval i, from offset s0 to s1 (s1 < s0: backward).
 * k1 holds f(s0, y) on entry and f(s1, y(s1)) on return. work: 8 n doubles. */
static int dp5_interval(rhs_t f, void *ctx, int n, long i, double s0, double s1, double *y, double *k1,
                        ode_t *o, double *w)
{
    double *k2 = w, *k3 = w + n, *k4 = w + 2 * n, *k5 = w + 3 * n, *k6 = w + 4 * n, *k7 = w + 5 * n;
    double *yn = w + 6 * n, *ys = w + 7 * n;
    const double dir = s1 >= s0 ? 1.0 : -1.0, len = fabs(s1 - s0);
    double s = s0, h = o->h, facmax = 5.0;
    if (!(h > 0.0) || h > len) h = len;
    while (dir * (s1 - s) > 1e-12 * len) {
        const double rem = fabs(s1 - s);
        int last = 0;
        double hh = h;
        if (hh >= rem * (1.0 - 1e-9)) {
            hh = rem;
            last = 1;
        }
        const double hs = dir * hh;
        int code = VC_OK;
#define STAGE(K, CS, EXPR)                                                   \
        if (code == VC_OK) {                                                 \
            for (int j = 0; j < n; ++j) ys[j] = y[j] + hs * (EXPR);          \
            code = f(ctx, i, s + (CS) * hs, ys, K);                          \
            o->nfev++;                                                       \
        }
        STAGE(k2, C2, A21 * k1[j])
        STAGE(k3, C3, A31 * k1[j] + A32 * k2[j])
        STAGE(k4, C4, A41 * k1[j] + A42 * k2[j] + A43 * k3[j])
        STAGE(k5, C5, A51 * k1[j] + A52 * k2[j] + A53 * k3[j] + A54 * k4[j])
        STAGE(k6, 1.0, A61 * k1[j] + A62 * k2[j] + A63 * k3[j] + A64 * k4[j] + A65 * k5[j])
#undef STAGE
        double err = 0.0;
        if (code == VC_OK) {
            for (int j = 0; j < n; ++j)
                yn[j] = y[j] + hs * (B1 * k1[j] + B3 * k3[j] + B4 * k4[j] + B5 * k5[j] + B6 * k6[j]);
            code = f(ctx, i, last ? s1 : s + hs, yn, k7);
            o->nfev++;
        }
        if (code == VC_NOTPD) {
            o->t_fail = s + hs;
            return code;
        }
        if (code == VC_OK) {
            for (int j = 0; j < n; ++j) {
                double e = hs * (E1 * k1[j] + E3 * k3[j] + E4 * k4[j] + E5 * k5[j] + E6 * k6[j] + E7 * k7[j]);
                double sc = o->atol + o->rtol * fmax(fabs(y[j]), fabs(yn[j]));
                err += (e / sc) * (e / sc);
            }
            err = sqrt(err / n);
            if (!isfinite(err)) code = VC_NONFINITE;
        }
        if (code == VC_OK && err <= 1.0) {
            for (int j = 0; j < o->nbound; ++j)
                if (!(fabs(yn[j]) < o->bound)) {  /* a finite escape of the accepted solution */
                    o->t_fail = s + hs;
                    return VC_ESCAPE;
                }
            memcpy(y, yn, sizeof(double) * n);
            memcpy(k1, k7, sizeof(double) * n);
            s = last ? s1 : s + hs;
            o->nstep++;
            if (err > o->max_err) o->max_err = err;
            double fac = err > 0.0 ? 0.9 * pow(err, -0.2) : facmax;
            fac = fmin(facmax, fmax(0.2, fac));
            double hnew = hh * fac;
            h = last ? fmax(hnew, h) : hnew;  /* a step cut short at the knot says little */
            facmax = 5.0;
        } else {
            /* rejected: error too large, or the trial left the domain (singular KKT,
             * non-finite): shorter step */
            double fac = (code == VC_OK) ? fmax(0.2, 0.9 * pow(err, -0.2)) : 0.25;
            h = hh * fac;
            facmax = 1.0;
            o->nrej++;
            if (h < 1e-13 * (len + 1.0)) {
                o->t_fail = s;
                return code == VC_OK ? VC_STEPSIZE : code;
            }
        }
        if (o->nfev > o->max_fev) {
            o->t_fail = s;
            return VC_MAXFEV;
        }
    }
    o->h = h;
    return VC_OK;
}

static void fill_info(double *info, const ode_t *o, int code, double t_fail)
{
    info[0] = (double)o->nfev;
    info[1] = (double)o->nstep;
    info[2] = (double)o->nrej;
    info[3] = t_fail;
    info[4] = (double)code;
    info[5] = o->max_err;
}

/* Integrate y' = f forward from y(t_0) = y0 over all knots; Y (n+1, ny) at the knots. */
static void sweep_forward(rhs_t f, void *ctx, int ny, long n, const double *tk, const double *y0, double rtol,
                          double atol, long max_fev, double *Y, double *info)
{
    double *w = malloc(sizeof(double) * 8 * ny), *y = malloc(sizeof(double) * ny), *k1 = malloc(sizeof(double) * ny);
    ode_t o = {rtol, atol, max_fev, 0, 0, 0, 0.0, 0.0, 0.0, 0, 0.0};
    memcpy(y, y0, sizeof(double) * ny);
    memcpy(Y, y, sizeof(double) * ny);
    int code = f(ctx, 0, 0.0, y, k1);
    o.nfev = 1;
    double t_fail = tk[0];
    for (long i = 0; i < n && code == VC_OK; ++i) {
        code = dp5_interval(f, ctx, ny, i, 0.0, tk[i + 1] - tk[i], y, k1, &o, w);
        if (code != VC_OK) {
            t_fail = tk[i] + o.t_fail;
            break;
        }
        memcpy(Y + (i + 1) * ny, y, sizeof(double) * ny);
    }
    fill_info(info, &o, code, t_fail);
    free(w); free(y); free(k1);
}

/* ------------------------------------------------------------------ dynamics */

typedef void (*kern_qdq)(long, const double *, const double *, double *);
typedef void (*kern_q)(long, const double *, double *);

typedef struct {
    int nq, nd, nk, nu, nc, nc1, nx, nuc;
    int *D, *K;
    double *Bmat, *damp;  /* (nq, nu), (nq) */
    double two_alpha, beta2;
    kern_qdq lag2;
    kern_q con1, con2;
    int l2_size, off_Lq, off_Lqdq, off_M;
    int c1_size, off_h, off_Dh;
    int c2_size, off_D2h;
    double *bl, *bc1, *bc2, *J, *b, *rhs;  /* work */
    int *piv;
} dyn_t;

void *vc_dyn_new(int nq, int nd, int nk, int nu, int nc, const int *D, const int *K, const double *Bmat,
                 const double *damp, double alpha, double beta, void *lag2, void *con1, void *con2,
                 const int *layout)
{
    dyn_t *d = calloc(1, sizeof(dyn_t));
    d->nq = nq; d->nd = nd; d->nk = nk; d->nu = nu; d->nc = nc; d->nc1 = nc > 0 ? nc : 1;
    d->nx = 2 * nq; d->nuc = nu + nk;
    d->D = malloc(sizeof(int) * (nd > 0 ? nd : 1));
    d->K = malloc(sizeof(int) * (nk > 0 ? nk : 1));
    memcpy(d->D, D, sizeof(int) * nd);
    memcpy(d->K, K, sizeof(int) * nk);
    d->Bmat = malloc(sizeof(double) * (nq * nu > 0 ? nq * nu : 1));
    memcpy(d->Bmat, Bmat, sizeof(double) * nq * nu);
    d->damp = malloc(sizeof(double) * nq);
    memcpy(d->damp, damp, sizeof(double) * nq);
    d->two_alpha = 2.0 * alpha;
    d->beta2 = beta * beta;
    d->lag2 = (kern_qdq)lag2;
    d->con1 = (kern_q)con1;
    d->con2 = (kern_q)con2;
    d->l2_size = layout[0]; d->off_Lq = layout[1]; d->off_Lqdq = layout[2]; d->off_M = layout[3];
    d->c1_size = layout[4]; d->off_h = layout[5]; d->off_Dh = layout[6];
    d->c2_size = layout[7]; d->off_D2h = layout[8];
    int m = nd + nc;
    d->bl = malloc(sizeof(double) * d->l2_size);
    d->bc1 = malloc(sizeof(double) * d->c1_size);
    d->bc2 = malloc(sizeof(double) * d->c2_size);
    d->J = malloc(sizeof(double) * (m * m > 0 ? m * m : 1));
    d->b = malloc(sizeof(double) * (m > 0 ? m : 1));
    d->rhs = malloc(sizeof(double) * nq);
    d->piv = malloc(sizeof(int) * (m > 0 ? m : 1));
    return d;
}

void vc_dyn_free(void *p)
{
    dyn_t *d = p;
    if (!d) return;
    free(d->D); free(d->K); free(d->Bmat); free(d->damp); free(d->bl); free(d->bc1); free(d->bc2);
    free(d->J); free(d->b); free(d->rhs); free(d->piv);
    free(d);
}

/* LU with partial pivoting, in place (m x m), then solve for b; 0 ok, 1 singular. Not
 * native_runtime.h's vt_lu_factor, which refuses only a zero pivot: this one also calls
 * the KKT matrix singular when its smallest pivot is below 1e-12 of its largest. */
static int lu_solve(int m, double *J, double *b, int *piv)
{
    double pmax = 0.0, pmin = INFINITY;
    for (int k = 0; k < m; ++k) {
        int p = k;
        double best = fabs(J[k * m + k]);
        for (int r = k + 1; r < m; ++r)
            if (fabs(J[r * m + k]) > best) { best = fabs(J[r * m + k]); p = r; }
        piv[k] = p;
        if (p != k) {
            for (int c = 0; c < m; ++c) { double t = J[k * m + c]; J[k * m + c] = J[p * m + c]; J[p * m + c] = t; }
            double t = b[k]; b[k] = b[p]; b[p] = t;
        }
        if (best > pmax) pmax = best;
        if (best < pmin) pmin = best;
        if (!(best > 0.0)) return 1;
        for (int r = k + 1; r < m; ++r) {
            double l = J[r * m + k] / J[k * m + k];
            J[r * m + k] = l;
            for (int c = k + 1; c < m; ++c) J[r * m + c] -= l * J[k * m + c];
            b[r] -= l * b[k];
        }
    }
    if (m && !(pmin > 1e-12 * pmax)) return 1;
    for (int k = m - 1; k >= 0; --k) {
        double s = b[k];
        for (int c = k + 1; c < m; ++c) s -= J[k * m + c] * b[c];
        b[k] = s / J[k * m + k];
    }
    return 0;
}

/* xdot = f(x, u) and the multipliers lam (may be NULL); see vitraj.dynamics.continuous */
static int dyn_f(dyn_t *d, const double *x, const double *uc, double *xdot, double *lam)
{
    const int nq = d->nq, nd = d->nd, nc = d->nc, nu = d->nu, nk = d->nk, m = nd + nc;
    const double *q = x, *dq = x + nq, *a = uc + nu;
    d->lag2(1, q, dq, d->bl);
    const double *Lq = d->bl + d->off_Lq, *Lqdq = d->bl + d->off_Lqdq, *M = d->bl + d->off_M;
    double *rhs = d->rhs;
    for (int i = 0; i < nq; ++i) {
        double s = Lq[i] - d->damp[i] * dq[i];
        for (int j = 0; j < nq; ++j) s -= Lqdq[j * nq + i] * dq[j];
        for (int j = 0; j < nu; ++j) s += d->Bmat[i * nu + j] * uc[j];
        rhs[i] = s;
    }
    double *J = d->J, *b = d->b;
    for (int r = 0; r < nd; ++r) {
        int i = d->D[r];
        double s = rhs[i];
        for (int c = 0; c < nk; ++c) s -= M[i * nq + d->K[c]] * a[c];
        b[r] = s;
        for (int c = 0; c < nd; ++c) J[r * m + c] = M[i * nq + d->D[c]];
    }
    if (nc) {
        d->con1(1, q, d->bc1);
        d->con2(1, q, d->bc2);
        const double *h = d->bc1 + d->off_h, *Ah = d->bc1 + d->off_Dh, *D2h = d->bc2 + d->off_D2h;
        for (int c = 0; c < nc; ++c) {
            const double *Ac = Ah + c * nq, *Hc = D2h + c * nq * nq;
            double gam = 0.0;
            for (int j = 0; j < nq; ++j) {
                double s = 0.0;
                for (int k = 0; k < nq; ++k) s += Hc[j * nq + k] * dq[k];
                gam += dq[j] * s;
            }
            for (int k = 0; k < nk; ++k) gam += Ac[d->K[k]] * a[k];
            if (d->two_alpha != 0.0 || d->beta2 != 0.0) {
                double hd = 0.0;
                for (int j = 0; j < nq; ++j) hd += Ac[j] * dq[j];
                gam += d->two_alpha * hd + d->beta2 * h[c];
            }
            b[nd + c] = -gam;
            for (int r = 0; r < nd; ++r) {
                J[r * m + nd + c] = -Ac[d->D[r]];
                J[(nd + c) * m + r] = Ac[d->D[r]];
            }
            for (int c2 = 0; c2 < nc; ++c2) J[(nd + c) * m + nd + c2] = 0.0;
        }
    }
    if (lu_solve(m, J, b, d->piv)) return VC_SINGULAR;
    for (int i = 0; i < nq; ++i) xdot[i] = dq[i];
    for (int r = 0; r < nd; ++r) xdot[nq + d->D[r]] = b[r];
    for (int k = 0; k < nk; ++k) xdot[nq + d->K[k]] = a[k];
    if (lam)
        for (int c = 0; c < nc; ++c) lam[c] = b[nd + c];
    return all_finite(2 * nq, xdot) ? VC_OK : VC_NONFINITE;
}

int vc_f(void *dyn, const double *x, const double *uc, double *xdot, double *lam)
{
    return dyn_f((dyn_t *)dyn, x, uc, xdot, lam);
}

/* ---------------------------------------------------------------- projection */

typedef struct {
    dyn_t *d;
    const double *alpha, *mu, *K;  /* piecewise: (n,4,nx), (n,4,nuc), (n,4,nuc*nx) */
    double *wa, *wm, *wK, *u;
} proj_ctx;

static int proj_rhs(void *p, long i, double s, const double *x, double *dx)
{
    proj_ctx *c = p;
    const int nx = c->d->nx, nuc = c->d->nuc;
    pc_eval(c->alpha, i, nx, s, c->wa);
    pc_eval(c->mu, i, nuc, s, c->wm);
    pc_eval(c->K, i, nuc * nx, s, c->wK);
    for (int r = 0; r < nuc; ++r) {
        double v = c->wm[r];
        for (int j = 0; j < nx; ++j) v += c->wK[r * nx + j] * (c->wa[j] - x[j]);
        c->u[r] = v;
    }
    return dyn_f(c->d, x, c->u, dx, NULL);
}

/* x(0) = alpha(0); xdot = f(x, mu + K (alpha - x)); X (n+1, nx) at the knots */
void vc_project(void *dyn, long n, const double *tk, const double *alpha, const double *mu, const double *K,
                const double *x0, double rtol, double atol, long max_fev, double *X, double *info)
{
    dyn_t *d = dyn;
    const int nx = d->nx, nuc = d->nuc;
    proj_ctx c = {d, alpha, mu, K, malloc(sizeof(double) * nx), malloc(sizeof(double) * nuc),
                  malloc(sizeof(double) * nuc * nx), malloc(sizeof(double) * nuc)};
    sweep_forward(proj_rhs, &c, nx, n, tk, x0, rtol, atol, max_fev, X, info);
    free(c.wa); free(c.wm); free(c.wK); free(c.u);
}

/* ------------------------------------------------------------ LQ: backward sweep */

typedef struct {
    int nx, nu, mode;  /* mode 0: Riccati P, r, c; mode 1: costate r with a fixed gain */
    const double *A, *B, *Q, *S, *R, *a, *b, *K;  /* piecewise; S, K may be NULL */
    double bound;
    double *wA, *wB, *wQ, *wS, *wR, *wa, *wb, *wK, *PBS, *X, *g, *L, *Ps;
} lq_ctx;

/* index of (i, j), i <= j, in the upper triangle of an n x n matrix packed by rows */
static int pk(int n, int i, int j)
{
    return i * n - i * (i - 1) / 2 + (j - i);
}

static void unpack_sym(int n, const double *p, double *M)
{
    for (int i = 0; i < n; ++i)
        for (int j = i; j < n; ++j) M[i * n + j] = M[j * n + i] = p[pk(n, i, j)];
}

/* a row of the backward sweep's output: packed (P, r, c) -> full (P, r, c) */
static void unpack_row(int nx, const double *p, double *full)
{
    const int np = nx * (nx + 1) / 2;
    unpack_sym(nx, p, full);
    memcpy(full + nx * nx, p + np, sizeof(double) * (nx + 1));
}

static void lq_data(lq_ctx *c, long i, double s)
{
    const int nx = c->nx, nu = c->nu;
    pc_eval(c->A, i, nx * nx, s, c->wA);
    pc_eval(c->B, i, nx * nu, s, c->wB);
    pc_eval(c->a, i, nx, s, c->wa);
    pc_eval(c->b, i, nu, s, c->wb);
    if (c->mode == 0) {
        pc_eval(c->Q, i, nx * nx, s, c->wQ);
        pc_eval(c->R, i, nu * nu, s, c->wR);
        if (c->S) pc_eval(c->S, i, nx * nu, s, c->wS);
    } else {
        pc_eval(c->K, i, nu * nx, s, c->wK);
    }
}

/* Riccati (mode 0), y = (P [nx*nx], r [nx], c [1]):
 *   -P' = A'P + PA - (PB+S) R^-1 (B'P+S') + Q,  K = R^-1 (B'P + S')
 *   -r' = A'r + a - K'g,  g = B'r + b           (= (A - BK)'r + a - K'b)
 *    c' = 1/2 g' R^-1 g
 * costate (mode 1), y = r: -r' = (A - BK)'r + a - K'b with the given K. */
static int lq_back_rhs(void *p, long i, double s, const double *y, double *dy)
{
    lq_ctx *c = p;
    const int nx = c->nx, nu = c->nu;
    lq_data(c, i, s);
    const double *A = c->wA, *B = c->wB;
    if (c->mode == 1) {
        const double *r = y, *K = c->wK;
        double *g = c->g;
        for (int k = 0; k < nu; ++k) {
            double v = c->wb[k];
            for (int l = 0; l < nx; ++l) v += B[l * nu + k] * r[l];
            g[k] = v;
        }
        for (int j = 0; j < nx; ++j) {
            double v = c->wa[j];
            for (int l = 0; l < nx; ++l) v += A[l * nx + j] * r[l];
            for (int k = 0; k < nu; ++k) v -= K[k * nx + j] * g[k];
            dy[j] = -v;
        }
        return all_finite(nx, dy) ? VC_OK : VC_NONFINITE;
    }
    /* y = (upper triangle of P packed by rows, r, c) */
    const int np = nx * (nx + 1) / 2;
    const double *r = y + np;
    double *PBS = c->PBS, *KT = c->X, *g = c->g, *L = c->L, *Ps = c->Ps;
    unpack_sym(nx, y, Ps);
    /* PBS = P B + S (nx x nu) */
    for (int l = 0; l < nx; ++l)
        for (int k = 0; k < nu; ++k) {
            double v = c->S ? c->wS[l * nu + k] : 0.0;
            for (int m = 0; m < nx; ++m) v += Ps[l * nx + m] * B[m * nu + k];
            PBS[l * nu + k] = v;
        }
    memcpy(L, c->wR, sizeof(double) * nu * nu);
    if (vt_chol_factor(nu, L)) return VC_NOTPD;
    /* K = R^-1 PBS' (nu x nx), kept transposed: KT = PBS R^-1 (nx x nu), KT[l][k] = K[k][l] */
    memcpy(KT, PBS, sizeof(double) * nx * nu);
    vt_chol_solve_rows(nu, L, KT, nx);
    for (int k = 0; k < nu; ++k) {
        double v = c->wb[k];
        for (int l = 0; l < nx; ++l) v += B[l * nu + k] * r[l];
        g[k] = v;
    }
    double *Rg = g + nu;
    memcpy(Rg, g, sizeof(double) * nu);
    vt_chol_solve_rows(nu, L, Rg, 1);
    /* -P' = sym(A'P + PA - PBS K + Q) */
    for (int i2 = 0; i2 < nx; ++i2)
        for (int j = i2; j < nx; ++j) {
            double v = c->wQ[i2 * nx + j] + c->wQ[j * nx + i2];
            for (int m = 0; m < nx; ++m) v += 2.0 * (A[m * nx + i2] * Ps[m * nx + j] + A[m * nx + j] * Ps[m * nx + i2]);
            for (int k = 0; k < nu; ++k) v -= PBS[i2 * nu + k] * KT[j * nu + k] + PBS[j * nu + k] * KT[i2 * nu + k];
            dy[pk(nx, i2, j)] = -0.5 * v;
        }
    /* -r' = A'r + a - K'g */
    for (int j = 0; j < nx; ++j) {
        double v = c->wa[j];
        for (int l = 0; l < nx; ++l) v += A[l * nx + j] * r[l];
        for (int k = 0; k < nu; ++k) v -= KT[j * nu + k] * g[k];
        dy[np + j] = -v;
    }
    double dc = 0.0;
    for (int k = 0; k < nu; ++k) dc += g[k] * Rg[k];
    dy[np + nx] = 0.5 * dc;
    return all_finite(np + nx + 1, dy) ? VC_OK : VC_NONFINITE;
}

static void lq_alloc(lq_ctx *c)
{
    const int nx = c->nx, nu = c->nu;
    c->wA = malloc(sizeof(double) * nx * nx); c->wB = malloc(sizeof(double) * nx * nu);
    c->wQ = malloc(sizeof(double) * nx * nx); c->wS = malloc(sizeof(double) * nx * nu);
    c->wR = malloc(sizeof(double) * nu * nu); c->wa = malloc(sizeof(double) * nx);
    c->wb = malloc(sizeof(double) * nu); c->wK = malloc(sizeof(double) * nu * nx);
    c->PBS = malloc(sizeof(double) * nx * nu); c->X = malloc(sizeof(double) * nx * nu);
    c->g = malloc(sizeof(double) * 2 * nu); c->L = malloc(sizeof(double) * nu * nu);
    c->Ps = malloc(sizeof(double) * nx * nx);
}

static void lq_free(lq_ctx *c)
{
    free(c->wA); free(c->wB); free(c->wQ); free(c->wS); free(c->wR); free(c->wa); free(c->wb); free(c->wK);
    free(c->PBS); free(c->X); free(c->g); free(c->L); free(c->Ps);
}

/* Backward from y(T) = yT over the knots; Y, DY (n+1, ny): values and slopes at the knots
 * (ny = nx*nx + nx + 1 in mode 0, nx in mode 1). Knots where the sweep did not get are NaN. */
void vc_backward(long n, const double *tk, int nx, int nu, int mode, const double *A, const double *B,
                 const double *Q, const double *S, const double *R, const double *a, const double *b,
                 const double *K, const double *yT, double bound, double rtol, double atol, long max_fev,
                 double *Y, double *DY, double *info)
{
    lq_ctx c;
    memset(&c, 0, sizeof(c));
    c.nx = nx; c.nu = nu; c.mode = mode; c.A = A; c.B = B; c.Q = Q; c.S = S; c.R = R; c.a = a; c.b = b;
    c.K = K; c.bound = bound;
    lq_alloc(&c);
    /* output rows: full P (nx*nx), r, c (mode 0) or r (mode 1); the state packs P */
    const int nyo = mode == 0 ? nx * nx + nx + 1 : nx;
    const int ny = mode == 0 ? nx * (nx + 1) / 2 + nx + 1 : nx;
    double *w = malloc(sizeof(double) * 8 * ny), *y = malloc(sizeof(double) * ny), *k1 = malloc(sizeof(double) * ny);
    ode_t o = {rtol, atol, max_fev, 0, 0, 0, 0.0, 0.0, 0.0, mode == 0 ? nx * (nx + 1) / 2 : 0, bound};
    for (long j = 0; j < (n + 1) * nyo; ++j) Y[j] = DY[j] = NAN;
    if (mode == 0) {
        for (int i2 = 0; i2 < nx; ++i2)
            for (int j = i2; j < nx; ++j) y[pk(nx, i2, j)] = 0.5 * (yT[i2 * nx + j] + yT[j * nx + i2]);
        memcpy(y + nx * (nx + 1) / 2, yT + nx * nx, sizeof(double) * (nx + 1));
    } else {
        memcpy(y, yT, sizeof(double) * ny);
    }
    const double hl = tk[n] - tk[n - 1];
    int code = lq_back_rhs(&c, n - 1, hl, y, k1);
    o.nfev = 1;
    double t_fail = tk[n];
#define STORE(I)                                                              \
    if (mode == 0) {                                                          \
        unpack_row(nx, y, Y + (I) * nyo);                                     \
        unpack_row(nx, k1, DY + (I) * nyo);                                   \
    } else {                                                                  \
        memcpy(Y + (I) * nyo, y, sizeof(double) * ny);                        \
        memcpy(DY + (I) * nyo, k1, sizeof(double) * ny);                      \
    }
    if (code == VC_OK) {
        STORE(n)
    }
    for (long i = n - 1; i >= 0 && code == VC_OK; --i) {
        code = dp5_interval(lq_back_rhs, &c, ny, i, tk[i + 1] - tk[i], 0.0, y, k1, &o, w);
        if (code != VC_OK) {
            t_fail = tk[i] + o.t_fail;
            break;
        }
        STORE(i)
    }
#undef STORE
    fill_info(info, &o, code, t_fail);
    lq_free(&c);
    free(w); free(y); free(k1);
}

/* ------------------------------------------------------------- LQ: forward sweep */

typedef struct {
    lq_ctx q;
    const double *Pc, *rc;  /* Hermite pieces of the backward sweep: (n,4,nx*nx), (n,4,nx) */
    double *wP, *wr, *v;
} fw_ctx;

/* v = -R^-1 ((B'P + S') z + B'r + b) */
static int fw_input(fw_ctx *c, long i, double s, const double *z, double *v)
{
    lq_ctx *q = &c->q;
    const int nx = q->nx, nu = q->nu;
    q->mode = 0;
    pc_eval(q->A, i, nx * nx, s, q->wA);
    pc_eval(q->B, i, nx * nu, s, q->wB);
    pc_eval(q->b, i, nu, s, q->wb);
    pc_eval(q->R, i, nu * nu, s, q->wR);
    if (q->S) pc_eval(q->S, i, nx * nu, s, q->wS);
    pc_eval(c->Pc, i, nx * nx, s, c->wP);
    pc_eval(c->rc, i, nx, s, c->wr);
    const double *B = q->wB, *P = c->wP;
    for (int k = 0; k < nu; ++k) {
        double val = q->wb[k];
        for (int l = 0; l < nx; ++l) {
            double h = q->S ? q->wS[l * nu + k] : 0.0;
            for (int m = 0; m < nx; ++m) h += B[m * nu + k] * 0.5 * (P[m * nx + l] + P[l * nx + m]);
            val += h * z[l] + B[l * nu + k] * c->wr[l];
        }
        v[k] = val;
    }
    memcpy(q->L, q->wR, sizeof(double) * nu * nu);
    if (vt_chol_factor(nu, q->L)) return VC_NOTPD;
    vt_chol_solve_rows(nu, q->L, v, 1);
    for (int k = 0; k < nu; ++k) v[k] = -v[k];
    return VC_OK;
}

static int fw_rhs(void *p, long i, double s, const double *z, double *dz)
{
    fw_ctx *c = p;
    const int nx = c->q.nx, nu = c->q.nu;
    int code = fw_input(c, i, s, z, c->v);
    if (code) return code;
    const double *A = c->q.wA, *B = c->q.wB;
    for (int j = 0; j < nx; ++j) {
        double v = 0.0;
        for (int l = 0; l < nx; ++l) v += A[j * nx + l] * z[l];
        for (int k = 0; k < nu; ++k) v += B[j * nu + k] * c->v[k];
        dz[j] = v;
    }
    return all_finite(nx, dz) ? VC_OK : VC_NONFINITE;
}

/* z(0) = 0, z' = A z + B v with the feedback law above; Z (n+1, nx) at the knots */
void vc_forward(long n, const double *tk, int nx, int nu, const double *A, const double *B, const double *S,
                const double *R, const double *b, const double *Pc, const double *rc, double rtol, double atol,
                long max_fev, double *Z, double *info)
{
    fw_ctx c;
    memset(&c, 0, sizeof(c));
    c.q.nx = nx; c.q.nu = nu; c.q.A = A; c.q.B = B; c.q.S = S; c.q.R = R; c.q.b = b;
    lq_alloc(&c.q);
    c.Pc = Pc; c.rc = rc;
    c.wP = malloc(sizeof(double) * nx * nx); c.wr = malloc(sizeof(double) * nx); c.v = malloc(sizeof(double) * nu);
    double *z0 = calloc(nx, sizeof(double));
    sweep_forward(fw_rhs, &c, nx, n, tk, z0, rtol, atol, max_fev, Z, info);
    lq_free(&c.q);
    free(c.wP); free(c.wr); free(c.v); free(z0);
}

/* ------------------------------------------------- tangent of the projection */

typedef struct {
    int nx, nu;
    const double *A, *B, *K, *beta, *nu_;  /* piecewise: (nx*nx), (nx*nu), (nu*nx), (nx), (nu) */
    double *wA, *wB, *wK, *wb, *wn, *v;
} tan_ctx;

/* z' = A z + B (nu + K (beta - z)): the projection's derivative DP(eta) (beta, nu) */
static int tan_rhs(void *p, long i, double s, const double *z, double *dz)
{
    tan_ctx *c = p;
    const int nx = c->nx, nu = c->nu;
    pc_eval(c->A, i, nx * nx, s, c->wA);
    pc_eval(c->B, i, nx * nu, s, c->wB);
    pc_eval(c->K, i, nu * nx, s, c->wK);
    pc_eval(c->beta, i, nx, s, c->wb);
    pc_eval(c->nu_, i, nu, s, c->wn);
    for (int k = 0; k < nu; ++k) {
        double v = c->wn[k];
        for (int j = 0; j < nx; ++j) v += c->wK[k * nx + j] * (c->wb[j] - z[j]);
        c->v[k] = v;
    }
    for (int j = 0; j < nx; ++j) {
        double v = 0.0;
        for (int l = 0; l < nx; ++l) v += c->wA[j * nx + l] * z[l];
        for (int k = 0; k < nu; ++k) v += c->wB[j * nu + k] * c->v[k];
        dz[j] = v;
    }
    return all_finite(nx, dz) ? VC_OK : VC_NONFINITE;
}

/* z(0) = beta(0) (the projection starts at alpha(0)) */
void vc_tangent(long n, const double *tk, int nx, int nu, const double *A, const double *B, const double *K,
                const double *beta, const double *nu_, double rtol, double atol, long max_fev, double *Z,
                double *info)
{
    tan_ctx c = {nx, nu, A, B, K, beta, nu_, malloc(sizeof(double) * nx * nx), malloc(sizeof(double) * nx * nu),
                 malloc(sizeof(double) * nu * nx), malloc(sizeof(double) * nx), malloc(sizeof(double) * nu),
                 malloc(sizeof(double) * nu)};
    double *z0 = malloc(sizeof(double) * nx);
    pc_eval(beta, 0, nx, 0.0, z0);
    sweep_forward(tan_rhs, &c, nx, n, tk, z0, rtol, atol, max_fev, Z, info);
    free(c.wA); free(c.wB); free(c.wK); free(c.wb); free(c.wn); free(c.v); free(z0);
}
