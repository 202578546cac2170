/* Time-varying discrete Riccati recursion, affine LQ solve and closed-loop adjoint
 * (hand-written runtime; the recursion and its structured form: docs/riccati.md).
 *
 * Conventions as vitraj.control.discrete: cost with a 1/2 factor, u = -K x - C.
 * All arrays row-major, time first: A (N,nx,nx), B (N,nx,nu), Q (N,nx,nx), R (N,nu,nu),
 * S (N,nx,nu) or NULL, PN (nx,nx); affine terms a (N,nx), b (N,nu), rN (nx). Q, R and S
 * may be constant: their time stride (sQ, sR, sS, in doubles) is then 0.
 * Optional extra weights QX, RX, SX (or NULL; strides sQX, sRX, sSX) enter as
 * Q + theta QX, R + theta RX, S + theta SX (Newton's curvature terms, without forming
 * the sums in memory).
 * Outputs K (N,nu,nx), P (N+1,nx,nx) and, when affine, C (N,nu), r (N+1,nx),
 * dX (N+1,nx), dU (N,nu) with dX[0] = 0.
 *
 * Structure (docs/riccati.md, section "Structure"): rows of [A_k B_k] that hold at most
 * one nonzero in A and one in B, in the same columns at every step ("integrator rows":
 * the kinematic configurations q_{k+1}^K = rho_k and velocities v_{k+1} =
 * (rho_k - q_k^K)/dt of vitraj's discrete systems), and columns of A that are zero at
 * every step (the velocities) are found once per call; the products with P then run
 * over the dense rows only, as BLAS calls (dgemm, dsyrk, dtrsm: scipy's, set by the
 * Python side with vt_set_blas, native_runtime.h). Without such rows the same code is
 * the dense recursion.
 *
 * vt_riccati returns -1 on success, the step k at which Gamma_k = R_k + B_k' P_{k+1} B_k
 * is not positive definite (Cholesky failure), or -2 when BLAS was not set. */
#define _GNU_SOURCE
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "native_runtime.h"

/* The structure of [A_k B_k] over all steps. */
typedef struct {
    int nd, ns, nuu;   /* dense rows, integrator rows, used columns of A */
    int nrun, *run0, *runi, *runn; /* dense rows as runs of consecutive rows: first row, index in drow, length */
    int *drow;         /* [nd] dense rows */
    int *srow, *sa, *sb; /* [ns] integrator rows, their A column and B column (-1: none) */
    int *ucol;         /* [nuu] columns of A that are nonzero somewhere */
    int *upos;         /* [nx] position of a column in ucol, or -1 */
} vt_struct;

static void find_structure(long N, int nx, int nu, const double *A, const double *B, vt_struct *st)
{
    /* per row, per step: how many nonzeros and where (branch-free scans); a row is an
     * integrator row when every step has at most one nonzero in A and one in B, in the
     * same columns */
    int *used = calloc(nx, sizeof(int)), *acol = malloc(sizeof(int) * nx), *bcol = malloc(sizeof(int) * nx);
    int *sparse = malloc(sizeof(int) * nx);
    st->drow = malloc(sizeof(int) * (nx + 1));
    st->srow = malloc(sizeof(int) * (nx + 1));
    st->sa = malloc(sizeof(int) * (nx + 1));
    st->sb = malloc(sizeof(int) * (nx + 1));
    st->ucol = malloc(sizeof(int) * (nx + 1));
    st->upos = malloc(sizeof(int) * (nx + 1));
    for (int r = 0; r < nx; ++r) { acol[r] = bcol[r] = -1; sparse[r] = 1; }
    for (long k = 0; k < N; ++k)
        for (int r = 0; r < nx; ++r) {
            const double *ar = A + (k * nx + r) * nx, *br = B + (k * nx + r) * nu;
            int na = 0, nb = 0, ca = -1, cb = -1;
            for (int c = 0; c < nx; ++c) {
                /* nonzero test on the bits (+0 and -0 are zero), so that the loop vectorizes */
                uint64_t bits;
                memcpy(&bits, ar + c, sizeof bits);
                const int nz = (bits << 1) != 0;
                na += nz;
                used[c] |= nz;
            }
            if (!sparse[r]) continue;
            for (int c = 0; c < nu; ++c) nb += br[c] != 0.0;
            if (na == 1) for (int c = 0; c < nx; ++c) if (ar[c] != 0.0) ca = c;
            if (nb == 1) for (int c = 0; c < nu; ++c) if (br[c] != 0.0) cb = c;
            if (na > 1 || nb > 1 || (ca >= 0 && acol[r] >= 0 && ca != acol[r]) || (cb >= 0 && bcol[r] >= 0 && cb != bcol[r]))
                sparse[r] = 0;
            if (ca >= 0) acol[r] = ca;
            if (cb >= 0) bcol[r] = cb;
        }
    st->nd = st->ns = st->nuu = 0;
    for (int r = 0; r < nx; ++r) {
        if (sparse[r]) { st->srow[st->ns] = r; st->sa[st->ns] = acol[r]; st->sb[st->ns] = bcol[r]; st->ns++; }
        else st->drow[st->nd++] = r;
    }
    for (int c = 0; c < nx; ++c) {
        st->upos[c] = used[c] ? st->nuu : -1;
        if (used[c]) st->ucol[st->nuu++] = c;
    }
    st->run0 = malloc(sizeof(int) * (nx + 1));
    st->runi = malloc(sizeof(int) * (nx + 1));
    st->runn = malloc(sizeof(int) * (nx + 1));
    st->nrun = 0;
    for (int i = 0; i < st->nd; ++i) {
        if (i > 0 && st->drow[i] == st->drow[i - 1] + 1) { st->runn[st->nrun - 1]++; continue; }
        st->run0[st->nrun] = st->drow[i]; st->runi[st->nrun] = i; st->runn[st->nrun] = 1; st->nrun++;
    }
    free(used); free(acol); free(bcol); free(sparse);
}

static void free_structure(vt_struct *st)
{
    free(st->drow); free(st->srow); free(st->sa); free(st->sb); free(st->ucol); free(st->upos);
    free(st->run0); free(st->runi); free(st->runn);
}

/* Md (nd x ncol) = [A_k[drow, ucol] | B_k[drow, :]], and the integrator rows' values. */
static void gather(const vt_struct *st, int nx, int nu, const double *Ak, const double *Bk, double *Md,
                   double *as, double *bs)
{
    int ncol = st->nuu + nu;
    for (int i = 0; i < st->nd; ++i) {
        const double *ar = Ak + st->drow[i] * nx;
        double *m = Md + i * ncol;
        for (int c = 0; c < st->nuu; ++c) m[c] = ar[st->ucol[c]];
        memcpy(m + st->nuu, Bk + st->drow[i] * nu, sizeof(double) * nu);
    }
    for (int s = 0; s < st->ns; ++s) {
        as[s] = st->sa[s] >= 0 ? Ak[st->srow[s] * nx + st->sa[s]] : 0.0;
        bs[s] = st->sb[s] >= 0 ? Bk[st->srow[s] * nu + st->sb[s]] : 0.0;
    }
}

long vt_riccati(long N, int nx, int nu, const double *A, const double *B, const double *Q, long sQ,
                const double *R, long sR, const double *S, long sS, const double *QX, long sQX,
                const double *RX, long sRX, const double *SX, long sSX, double theta, const double *PN,
                const double *a, const double *b, const double *rN, int affine, double *K, double *P, double *C,
                double *r, double *dX, double *dU)
{
    if (!vt_have_blas()) return -2;
    const int blas_prev = vt_blas_serial();
    vt_struct st;
    find_structure(N, nx, nu, A, B, &st);
    const int nd = st.nd, ns = st.ns, nuu = st.nuu, ncol = nuu + nu;
    double *Md = malloc(sizeof(double) * (nd * ncol + 1));
    double *PM = malloc(sizeof(double) * (nx * ncol + 1));
    double *W = malloc(sizeof(double) * (ncol * ncol + 1)), *G = malloc(sizeof(double) * (nu * nu + 1));
    double *Y = malloc(sizeof(double) * (nu * nx + 1)), *as = malloc(sizeof(double) * (ns + 1));
    double *bs = malloc(sizeof(double) * (ns + 1)), *g = malloc(sizeof(double) * (nu + 1));
    double *t = malloc(sizeof(double) * (ncol + nx + 1));
    long fail = -1;
    const char U = 'U', Rt = 'R', Nn = 'N', T = 'T';
    const double one = 1.0;
    memcpy(P + N * nx * nx, PN, sizeof(double) * nx * nx);
    if (affine) memcpy(r + N * nx, rN, sizeof(double) * nx);
    for (long k = N - 1; k >= 0; --k) {
        const double *Ak = A + k * nx * nx, *Bk = B + k * nx * nu, *Pn = P + (k + 1) * nx * nx;
        const double *Qk = Q + k * sQ, *Rk = R + k * sR, *Sk = S ? S + k * sS : NULL;
        const double *QXk = QX ? QX + k * sQX : NULL, *RXk = RX ? RX + k * sRX : NULL, *SXk = SX ? SX + k * sSX : NULL;
        double *Kk = K + k * nu * nx, *Pk = P + k * nx * nx;
        gather(&st, nx, nu, Ak, Bk, Md, as, bs);
        /* PM = P_{k+1} M (nx x ncol), M = [A[:, ucol] | B]: dense rows by BLAS, one call
         * per run of consecutive dense rows (P is symmetric, so its columns of a run are
         * the transposed rows, read in place) */
        for (int g = 0; g < st.nrun; ++g)
            vt_mm('T', 'N', nx, ncol, st.runn[g], 1.0, Pn + st.run0[g] * nx, nx, Md + st.runi[g] * ncol, ncol,
                  g ? 1.0 : 0.0, PM, ncol);
        if (st.nrun == 0) memset(PM, 0, sizeof(double) * nx * ncol);
        for (int s = 0; s < ns; ++s) {
            const int rs = st.srow[s], ca = st.sa[s] >= 0 ? st.upos[st.sa[s]] : -1, cb = st.sb[s];
            for (int i = 0; i < nx; ++i) {
                const double p = Pn[i * nx + rs];
                if (ca >= 0) PM[i * ncol + ca] += as[s] * p;
                if (cb >= 0) PM[i * ncol + nuu + cb] += bs[s] * p;
            }
        }
        /* W = M' P_{k+1} M (ncol x ncol) */
        for (int g = 0; g < st.nrun; ++g)
            vt_mm('T', 'N', ncol, ncol, st.runn[g], 1.0, Md + st.runi[g] * ncol, ncol, PM + st.run0[g] * ncol, ncol,
                  g ? 1.0 : 0.0, W, ncol);
        if (st.nrun == 0) memset(W, 0, sizeof(double) * ncol * ncol);
        for (int s = 0; s < ns; ++s) {
            const double *pr = PM + st.srow[s] * ncol;
            if (st.sa[s] >= 0) { double *w = W + st.upos[st.sa[s]] * ncol; for (int j = 0; j < ncol; ++j) w[j] += as[s] * pr[j]; }
            if (st.sb[s] >= 0) { double *w = W + (nuu + st.sb[s]) * ncol; for (int j = 0; j < ncol; ++j) w[j] += bs[s] * pr[j]; }
        }
        /* Gamma = R + B'PB (symmetrized), H = B'PA + S' (into Y, nu x nx) */
        for (int i = 0; i < nu; ++i)
            for (int j = 0; j < nu; ++j) {
                double g = Rk[i * nu + j] + Rk[j * nu + i] + W[(nuu + i) * ncol + nuu + j] + W[(nuu + j) * ncol + nuu + i];
                if (RXk) g += theta * (RXk[i * nu + j] + RXk[j * nu + i]);
                G[i * nu + j] = 0.5 * g;
            }
        for (int i = 0; i < nu; ++i) {
            double *y = Y + i * nx;
            if (Sk) for (int j = 0; j < nx; ++j) y[j] = Sk[j * nu + i];
            else memset(y, 0, sizeof(double) * nx);
            if (SXk) for (int j = 0; j < nx; ++j) y[j] += theta * SXk[j * nu + i];
            for (int c = 0; c < nuu; ++c) y[st.ucol[c]] += W[(nuu + i) * ncol + c];
        }
        if (vt_chol_factor(nu, G) != 0) { fail = k; break; }
        if (affine) {  /* g = b + B' r_{k+1}, before H is overwritten */
            const double *rn = r + (k + 1) * nx;
            for (int i = 0; i < nu; ++i) g[i] = b[k * nu + i];
            for (int i = 0; i < nd; ++i) {
                const double x = rn[st.drow[i]], *m = Md + i * ncol + nuu;
                for (int j = 0; j < nu; ++j) g[j] += m[j] * x;
            }
            for (int s = 0; s < ns; ++s) if (st.sb[s] >= 0) g[st.sb[s]] += bs[s] * rn[st.srow[s]];
        }
        /* Y = L^{-1} H, K = L^{-T} Y (column-major: Y' = H' L^{-T}, K' = Y' L^{-1}) */
        int inx = nx, inu = nu;
        vt_trsm_(&Rt, &U, &Nn, &Nn, &inx, &inu, &one, G, &inu, Y, &inx);
        memcpy(Kk, Y, sizeof(double) * nu * nx);
        vt_trsm_(&Rt, &U, &T, &Nn, &inx, &inu, &one, G, &inu, Kk, &inx);
        /* P_k = Q + A'PA - H'K = sym(Q + A'PA) - Y'Y, in one strided pass: T = Q + A'PA
         * (rows, as stored), lower(T) -= 2 Y'Y, then P_ij = (T_ij + T_ji)/2 off the diagonal
         * and P_ii = T_ii + (Y'Y)_ii */
        memcpy(Pk, Qk, sizeof(double) * nx * nx);
        if (QXk)
            for (int i = 0; i < nx * nx; ++i) Pk[i] += theta * QXk[i];
        for (int c = 0; c < nuu; ++c) {
            double *pr = Pk + st.ucol[c] * nx;
            const double *w = W + c * ncol;
            for (int e = 0; e < nuu; ++e) pr[st.ucol[e]] += w[e];
        }
        const double mtwo = -2.0;
        vt_syrk_(&U, &Nn, &inx, &inu, &mtwo, Y, &inx, &one, Pk, &inx);  /* row-major lower */
        for (int i = 0; i < nx; ++i) t[i] = 0.0;
        for (int l = 0; l < nu; ++l) {
            const double *y = Y + l * nx;
            for (int i = 0; i < nx; ++i) t[i] += y[i] * y[i];
        }
        for (int i = 0; i < nx; ++i) {
            double *pi = Pk + i * nx;
            for (int j = 0; j < i; ++j) {
                const double m = 0.5 * (pi[j] + Pk[j * nx + i]);
                pi[j] = m;
                Pk[j * nx + i] = m;
            }
            pi[i] += t[i];
        }
        if (affine) {
            const double *rn = r + (k + 1) * nx;
            double *rk = r + k * nx, *Ck = C + k * nu;
            memcpy(Ck, g, sizeof(double) * nu);
            vt_chol_solve_rows(nu, G, Ck, 1);
            /* r_k = a_k + A' r_{k+1} - K' g */
            for (int i = 0; i < nx; ++i) rk[i] = a[k * nx + i];
            for (int c = 0; c < nuu; ++c) t[c] = 0.0;
            for (int i = 0; i < nd; ++i) {
                const double x = rn[st.drow[i]], *m = Md + i * ncol;
                for (int c = 0; c < nuu; ++c) t[c] += m[c] * x;
            }
            for (int s = 0; s < ns; ++s) if (st.sa[s] >= 0) t[st.upos[st.sa[s]]] += as[s] * rn[st.srow[s]];
            for (int c = 0; c < nuu; ++c) rk[st.ucol[c]] += t[c];
            for (int l = 0; l < nu; ++l) {
                const double gl = g[l], *kr = Kk + l * nx;
                for (int i = 0; i < nx; ++i) rk[i] -= kr[i] * gl;
            }
        }
    }
    if (fail < 0 && affine) {
        memset(dX, 0, sizeof(double) * nx);
        for (long k = 0; k < N; ++k) {
            const double *Ak = A + k * nx * nx, *Bk = B + k * nx * nu, *Kk = K + k * nu * nx;
            const double *x = dX + k * nx;
            double *u = dU + k * nu, *xn = dX + (k + 1) * nx;
            for (int i = 0; i < nu; ++i) {
                double s = -C[k * nu + i];
                for (int l = 0; l < nx; ++l) s -= Kk[i * nx + l] * x[l];
                u[i] = s;
            }
            gather(&st, nx, nu, Ak, Bk, Md, as, bs);
            for (int c = 0; c < nuu; ++c) t[c] = x[st.ucol[c]];
            for (int j = 0; j < nu; ++j) t[nuu + j] = u[j];
            for (int i = 0; i < nd; ++i) {
                const double *m = Md + i * ncol;
                double s = 0.0;
                for (int c = 0; c < ncol; ++c) s += m[c] * t[c];
                xn[st.drow[i]] = s;
            }
            for (int s = 0; s < ns; ++s)
                xn[st.srow[s]] = (st.sa[s] >= 0 ? as[s] * x[st.sa[s]] : 0.0) + (st.sb[s] >= 0 ? bs[s] * u[st.sb[s]] : 0.0);
        }
    }
    free(Md); free(PM); free(W); free(G); free(Y); free(as); free(bs); free(g); free(t);
    free_structure(&st);
    vt_blas_restore(blas_prev);
    return fail;
}

/* Closed-loop adjoint z_N = rN, z_k = a_k - K_k' b_k + (A_k - B_k K_k)' z_{k+1}. */
void vt_adjoint(long N, int nx, int nu, const double *A, const double *B, const double *K,
                const double *a, const double *b, const double *rN, double *z)
{
    double *w = malloc(sizeof(double) * (nu + 1));
    memcpy(z + N * nx, rN, sizeof(double) * nx);
    for (long k = N - 1; k >= 0; --k) {
        const double *Ak = A + k * nx * nx, *Bk = B + k * nx * nu, *Kk = K + k * nu * nx, *zn = z + (k + 1) * nx;
        double *zk = z + k * nx;
        /* w = b_k + B' z_{k+1};  z_k = a_k + A' z_{k+1} - K' w (row-wise: contiguous) */
        for (int i = 0; i < nu; ++i) w[i] = b[k * nu + i];
        for (int i = 0; i < nx; ++i) zk[i] = a[k * nx + i];
        for (int l = 0; l < nx; ++l) {
            const double zl = zn[l];
            if (zl == 0.0) continue;
            const double *ar = Ak + l * nx, *br = Bk + l * nu;
            for (int i = 0; i < nu; ++i) w[i] += br[i] * zl;
            for (int i = 0; i < nx; ++i) zk[i] += ar[i] * zl;
        }
        for (int l = 0; l < nu; ++l) {
            const double wl = w[l], *kr = Kk + l * nx;
            for (int i = 0; i < nx; ++i) zk[i] -= kr[i] * wl;
        }
    }
    free(w);
}
