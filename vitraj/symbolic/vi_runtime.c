/* Midpoint variational integrator step and simulation loop (hand-written runtime).
 *
 * Included at the end of each model's generated kernel file, which defines
 *   NQ, ND, NK, NC, NU, NC1 (= max(NC, 1)), LAG2_SIZE, CON1_SIZE,
 *   OFF_L, OFF_Lq, OFF_Ldq, OFF_Lqq, OFF_Lqdq, OFF_Ldqdq, OFF_h, OFF_Dh,
 *   static const int DYN[], KIN[], INCFG[]; static const double DAMP[];
 *   void lag2(const double *q, const double *dq, double *out);
 *   void con1(const double *q, double *out);
 *
 * Equations (dynamic rows i only), with qm = (q1 + q2)/2, v = (q2 - q1)/dt:
 *   R1_i = p1_i + dt/2 Lq_i - Ldq_i - c_i (q2_i - q1_i) + dt (B u)_i - sum_c Dh(q1)[c,i] lam_c
 *   R2_c = h_c(q2)
 * solved by Newton on (q2^D, lam) with the exact Jacobian; then p2_i = dt/2 Lq_i + Ldq_i.
 */
#include <math.h>
#include <string.h>

#define NSYS (ND + NC)

/* status codes */
#define VT_OK 0
#define VT_MAXITER 1
#define VT_SINGULAR 2
#define VT_NONFINITE 3

/* LU with partial pivoting, solves A x = b in place (A n x n row-major). */
static int vt_lu_solve(int n, double *A, double *b)
{
    for (int k = 0; k < n; ++k) {
        int piv = k;
        double best = fabs(A[k * n + k]);
        for (int i = k + 1; i < n; ++i) {
            double a = fabs(A[i * n + k]);
            if (a > best) { best = a; piv = i; }
        }
        if (!(best > 1e-300)) return -1;
        if (piv != k) {
            for (int j = 0; j < n; ++j) { double t = A[k * n + j]; A[k * n + j] = A[piv * n + j]; A[piv * n + j] = t; }
            double t = b[k]; b[k] = b[piv]; b[piv] = t;
        }
        double inv = 1.0 / A[k * n + k];
        for (int i = k + 1; i < n; ++i) {
            double f = A[i * n + k] * inv;
            if (f == 0.0) continue;
            A[i * n + k] = f;
            for (int j = k + 1; j < n; ++j) A[i * n + j] -= f * A[k * n + j];
            b[i] -= f * b[k];
        }
    }
    for (int i = n - 1; i >= 0; --i) {
        double s = b[i];
        for (int j = i + 1; j < n; ++j) s -= A[i * n + j] * b[j];
        b[i] = s / A[i * n + i];
    }
    return 0;
}

/* One step. q2 holds the initial guess on entry (its kinematic entries are
 * overwritten by rho), lam the multiplier guess. Returns a status code. */
int vt_step(double dt, const double *q1, const double *p1, const double *u1, const double *rho,
            double *q2, double *p2, double *lam, double tol, int max_iter,
            double *res_out, int *iter_out)
{
    double lag[LAG2_SIZE], c1[CON1_SIZE], c2[CON1_SIZE];
    double qm[NQ], v[NQ], J[NSYS * NSYS + 1], R[NSYS + 1], Bu[NQ];
    double res = INFINITY;
    memset(Bu, 0, sizeof Bu);
    for (int j = 0; j < NU; ++j) Bu[INCFG[j]] += u1[j];
    for (int k = 0; k < NK; ++k) q2[KIN[k]] = rho[k];
    if (NC > 0) con1(q1, c1);
    const double *Dh1 = c1 + OFF_Dh;
    int it = 0, tiny_step = 0;
    /* damped Newton: a step that does not decrease the residual is halved (from the
     * previous iterate, reusing its direction) before a new Jacobian is formed */
    double prev_q[ND + 1], prev_lam[NC1], delta[NSYS + 1], prev_res = INFINITY, t = 1.0;
    int have_prev = 0, evals = 0;
    for (;; ++it) {
        for (int i = 0; i < NQ; ++i) { qm[i] = 0.5 * (q1[i] + q2[i]); v[i] = (q2[i] - q1[i]) / dt; }
        lag2(qm, v, lag);
        if (NC > 0) con1(q2, c2);
        res = 0.0;
        for (int r = 0; r < ND; ++r) {
            int i = DYN[r];
            double x = p1[r] + 0.5 * dt * lag[OFF_Lq + i] - lag[OFF_Ldq + i]
                       - DAMP[i] * (q2[i] - q1[i]) + dt * Bu[i];
            for (int c = 0; c < NC; ++c) x -= Dh1[c * NQ + i] * lam[c];
            R[r] = x;
        }
        for (int c = 0; c < NC; ++c) R[ND + c] = c2[OFF_h + c];
        int nonfinite = 0;
        for (int r = 0; r < NSYS; ++r) {
            double a = fabs(R[r]);
            if (!(a == a) || isinf(a)) { nonfinite = 1; res = INFINITY; break; }
            if (a > res) res = a;
        }
        ++evals;
        if (have_prev && res > tol && res > (1.0 - 1e-4 * t) * prev_res && t > 1.0 / 256 && evals < 4 * max_iter + 8) {
            t *= 0.5;
            for (int r = 0; r < ND; ++r) q2[DYN[r]] = prev_q[r] + t * delta[r];
            for (int c = 0; c < NC; ++c) lam[c] = prev_lam[c] + t * delta[ND + c];
            --it;
            continue;
        }
        if (nonfinite) { *res_out = res; *iter_out = it; return VT_NONFINITE; }
        /* converged, or the last Newton step was at round-off level (residual floor) */
        if (res <= tol || tiny_step) break;
        if (it >= max_iter) { *res_out = res; *iter_out = it; return VT_MAXITER; }
        for (int r = 0; r < ND; ++r) {
            int i = DYN[r];
            for (int s = 0; s < ND; ++s) {
                int j = DYN[s];
                J[r * NSYS + s] = 0.25 * dt * lag[OFF_Lqq + i * NQ + j]
                                  + 0.5 * lag[OFF_Lqdq + i * NQ + j] - 0.5 * lag[OFF_Lqdq + j * NQ + i]
                                  - lag[OFF_Ldqdq + i * NQ + j] / dt - (i == j ? DAMP[i] : 0.0);
            }
            for (int c = 0; c < NC; ++c) J[r * NSYS + ND + c] = -Dh1[c * NQ + i];
        }
        for (int c = 0; c < NC; ++c) {
            const double *Dh2 = c2 + OFF_Dh + c * NQ;
            for (int s = 0; s < ND; ++s) J[(ND + c) * NSYS + s] = Dh2[DYN[s]];
            for (int c2i = 0; c2i < NC; ++c2i) J[(ND + c) * NSYS + ND + c2i] = 0.0;
        }
        for (int r = 0; r < NSYS; ++r) R[r] = -R[r];
        if (vt_lu_solve(NSYS, J, R) != 0) { *res_out = res; *iter_out = it; return VT_SINGULAR; }
        double dmax = 0.0, qmax = 0.0;
        for (int r = 0; r < ND; ++r) prev_q[r] = q2[DYN[r]];
        for (int c = 0; c < NC; ++c) prev_lam[c] = lam[c];
        for (int r = 0; r < NSYS; ++r) delta[r] = R[r];
        prev_res = res;
        have_prev = 1;
        t = 1.0;
        for (int r = 0; r < ND; ++r) {
            q2[DYN[r]] += R[r];
            if (fabs(R[r]) > dmax) dmax = fabs(R[r]);
            if (fabs(q2[DYN[r]]) > qmax) qmax = fabs(q2[DYN[r]]);
        }
        for (int c = 0; c < NC; ++c) lam[c] += R[ND + c];
        tiny_step = dmax <= 8.0 * 2.220446049250313e-16 * (1.0 + qmax) && res <= 1e3 * tol;
    }
    for (int r = 0; r < ND; ++r) {
        int i = DYN[r];
        p2[r] = 0.5 * dt * lag[OFF_Lq + i] + lag[OFF_Ldq + i];
    }
    *res_out = res;
    *iter_out = it;
    return VT_OK;
}

/* Simulate `steps` steps. q: (steps+1, NQ) with q[0] set and q[1] an initial guess
 * for the first step; p: (steps+1, ND) with p[0] set; rho: (steps, NK); u: (steps, NU);
 * lam: (steps, NC1), lam[0] a guess. On failure returns the status and writes the
 * failing step, residual and iteration count to info = {step, iters, residual}. */
int vt_simulate(double dt, long steps, double *q, double *p, const double *rho, const double *u,
                double *lam, double tol, int max_iter, double *info)
{
    double res = 0.0;
    int iters = 0;
    for (long k = 0; k < steps; ++k) {
        double *q1 = q + k * NQ, *q2 = q + (k + 1) * NQ;
        if (k > 0) {
            for (int i = 0; i < NQ; ++i) q2[i] = 2.0 * q1[i] - q1[i - NQ];
            for (int c = 0; c < NC; ++c) lam[k * NC1 + c] = lam[(k - 1) * NC1 + c];
        }
        int st = vt_step(dt, q1, p + k * ND, u + k * NU, rho + k * NK, q2, p + (k + 1) * ND,
                         lam + k * NC1, tol, max_iter, &res, &iters);
        if (st != VT_OK) {
            info[0] = (double)k; info[1] = (double)iters; info[2] = res;
            return st;
        }
    }
    info[0] = (double)steps; info[1] = (double)iters; info[2] = res;
    return VT_OK;
}

/* Projection (PRONTO): X_0 = alpha_0, U_k = mu_k + K_k (alpha_k - X_k), X_{k+1} = f(X_k, U_k).
 * State X = (q [NQ], p [ND], v [NK]); input U = (u [NU], rho [NK]).
 * alpha: (steps+1, NX); mu: (steps, NUU); K: (steps, NUU, NX) row-major.
 * Outputs X: (steps+1, NX), U: (steps, NUU), lam: (steps, NC1). */
#define NX (NQ + ND + NK)
#define NUU (NU + NK)
int vt_project(double dt, long steps, const double *alpha, const double *mu, const double *K,
               double *X, double *U, double *lam, double tol, int max_iter, double *info)
{
    double res = 0.0, e[NX + 1];
    int iters = 0;
    for (int i = 0; i < NX; ++i) X[i] = alpha[i];
    for (int c = 0; c < NC; ++c) lam[c] = 0.0;
    for (long k = 0; k < steps; ++k) {
        const double *xk = X + k * NX, *ak = alpha + k * NX, *Kk = K + k * NUU * NX;
        double *uk = U + k * NUU, *x2 = X + (k + 1) * NX;
        for (int i = 0; i < NX; ++i) e[i] = ak[i] - xk[i];
        for (int r = 0; r < NUU; ++r) {
            double s = mu[k * NUU + r];
            for (int i = 0; i < NX; ++i) s += Kk[r * NX + i] * e[i];
            uk[r] = s;
        }
        /* initial guess: the curve's own next configuration alpha_{k+1} (the projection
         * tracks it, and for a small line-search step it is nearly the solution);
         * on failure, retry from constant-velocity extrapolation */
        double lam0[NC1];
        if (k > 0) for (int c = 0; c < NC; ++c) lam[k * NC1 + c] = lam[(k - 1) * NC1 + c];
        for (int c = 0; c < NC; ++c) lam0[c] = lam[k * NC1 + c];
        for (int i = 0; i < NQ; ++i) x2[i] = alpha[(k + 1) * NX + i];
        int st = vt_step(dt, xk, xk + NQ, uk, uk + NU, x2, x2 + NQ, lam + k * NC1, tol, max_iter, &res, &iters);
        if (st != VT_OK) {
            for (int c = 0; c < NC; ++c) lam[k * NC1 + c] = lam0[c];
            for (int i = 0; i < NQ; ++i) x2[i] = k > 0 ? 2.0 * xk[i] - xk[i - NX] : xk[i];
            st = vt_step(dt, xk, xk + NQ, uk, uk + NU, x2, x2 + NQ, lam + k * NC1, tol, max_iter, &res, &iters);
        }
        if (st != VT_OK) {
            info[0] = (double)k; info[1] = (double)iters; info[2] = res;
            return st;
        }
        for (int j = 0; j < NK; ++j) x2[NQ + ND + j] = (uk[NU + j] - xk[KIN[j]]) / dt;
    }
    info[0] = (double)steps; info[1] = (double)iters; info[2] = res;
    return VT_OK;
}
