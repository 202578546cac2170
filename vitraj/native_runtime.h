/* Shared helpers of vitraj's hand-written C runtimes (vitraj/native.py builds them):
 * BLAS taken from scipy, row-major matrix products, and a parallel loop over steps.
 *
 * BLAS. The runtimes call the optimized BLAS that scipy ships (Fortran convention,
 * 32-bit integers) through function pointers that the Python side passes once
 * (vt_set_blas, with native.blas_pointers). Each runtime calls BLAS on small blocks
 * (tens of rows), where BLAS's own threads cost more than they give, and spreads its
 * work over the steps of a trajectory instead: while a runtime function runs, BLAS is
 * kept to the calling thread (OpenBLAS's thread-local setting, when the library has
 * it).
 *
 * Linear algebra. vt_lu_factor / vt_lu_solve_many / vt_lu_solve_vec: LU with partial
 * pivoting of the small step Jacobians (row-major); vt_chol_factor / vt_chol_solve_rows:
 * Cholesky factors of the small positive definite blocks of the Riccati recursions.
 *
 * Threads. vt_parallel(n, body, ctx, workers) runs body(ctx, lo, hi, worker) on
 * contiguous ranges of [0, n) in `workers` threads (POSIX threads; the calling thread is
 * worker 0); the Python side chooses how many (native.workers_for). */
#ifndef VITRAJ_NATIVE_RUNTIME_H
#define VITRAJ_NATIVE_RUNTIME_H

#include <dlfcn.h>
#include <pthread.h>
#include <stdlib.h>

typedef void (*vt_dgemm_t)(const char *, const char *, const int *, const int *, const int *, const double *,
                           const double *, const int *, const double *, const int *, const double *, double *,
                           const int *);
typedef void (*vt_dsyrk_t)(const char *, const char *, const int *, const int *, const double *, const double *,
                           const int *, const double *, double *, const int *);
typedef void (*vt_dtrsm_t)(const char *, const char *, const char *, const char *, const int *, const int *,
                           const double *, const double *, const int *, double *, const int *);
typedef int (*vt_set_local_t)(int);

static vt_dgemm_t vt_gemm_ = 0;
static vt_dsyrk_t vt_syrk_ = 0;
static vt_dtrsm_t vt_trsm_ = 0;
static vt_set_local_t vt_blas_local_ = 0;

/* Called once by the Python side with the addresses of dgemm, dsyrk and dtrsm. */
void vt_set_blas(void *gemm, void *syrk, void *trsm)
{
    vt_gemm_ = (vt_dgemm_t)gemm;
    vt_syrk_ = (vt_dsyrk_t)syrk;
    vt_trsm_ = (vt_dtrsm_t)trsm;
    Dl_info info;
    if (gemm && dladdr(gemm, &info) && info.dli_fname) {
        void *h = dlopen(info.dli_fname, RTLD_LAZY | RTLD_NOLOAD);
        if (h) vt_blas_local_ = (vt_set_local_t)dlsym(h, "openblas_set_num_threads_local");
    }
}

static int vt_have_blas(void) { return vt_gemm_ && vt_syrk_ && vt_trsm_; }

/* Keep BLAS on the calling thread; returns what to restore with vt_blas_restore. */
static int vt_blas_serial(void) { return vt_blas_local_ ? vt_blas_local_(1) : 0; }
static void vt_blas_restore(int previous) { if (vt_blas_local_ && previous > 0) vt_blas_local_(previous); }

/* Row-major C (m x n, ldc) = alpha op(A) op(B) + beta C, op(A) m x k, op(B) k x n
 * ('N' or 'T'): the column-major BLAS computes the transpose, C' = op(B)' op(A)'. */
static void vt_mm(char ta, char tb, int m, int n, int k, double alpha, const double *A, int lda, const double *B,
                  int ldb, double beta, double *C, int ldc)
{
    if (m <= 0 || n <= 0) return;
    if (k <= 0) {
        for (int i = 0; i < m; ++i)
            for (int j = 0; j < n; ++j) C[i * ldc + j] = beta == 0.0 ? 0.0 : beta * C[i * ldc + j];
        return;
    }
    vt_gemm_(&tb, &ta, &n, &m, &k, &alpha, B, &ldb, A, &lda, &beta, C, &ldc);
}

/* LU with partial pivoting of the n x n matrix M in place (row-major); piv[k] is the row
 * swapped with k. Returns 0, or -1 when singular. */
#include <math.h>

static int vt_lu_factor(int n, double *M, int *piv)
{
    for (int k = 0; k < n; ++k) {
        int p = k;
        double best = fabs(M[k * n + k]);
        for (int i = k + 1; i < n; ++i)
            if (fabs(M[i * n + k]) > best) { best = fabs(M[i * n + k]); p = i; }
        piv[k] = p;
        if (!(best > 1e-300)) return -1;
        if (p != k)
            for (int j = 0; j < n; ++j) { double t = M[k * n + j]; M[k * n + j] = M[p * n + j]; M[p * n + j] = t; }
        const double inv = 1.0 / M[k * n + k];
        for (int i = k + 1; i < n; ++i) {
            const double f = M[i * n + k] * inv;
            M[i * n + k] = f;
            if (f != 0.0)
                for (int j = k + 1; j < n; ++j) M[i * n + j] -= f * M[k * n + j];
        }
    }
    return 0;
}

/* Solve M X = R in place for R (n x m, row-major) with the factors of vt_lu_factor. */
static void vt_lu_solve_many(int n, const double *M, const int *piv, double *R, int m)
{
    for (int k = 0; k < n; ++k)
        if (piv[k] != k)
            for (int j = 0; j < m; ++j) { double t = R[k * m + j]; R[k * m + j] = R[piv[k] * m + j]; R[piv[k] * m + j] = t; }
    for (int i = 1; i < n; ++i)
        for (int k = 0; k < i; ++k) {
            const double f = M[i * n + k];
            if (f != 0.0)
                for (int j = 0; j < m; ++j) R[i * m + j] -= f * R[k * m + j];
        }
    for (int i = n - 1; i >= 0; --i) {
        for (int k = i + 1; k < n; ++k) {
            const double f = M[i * n + k];
            if (f != 0.0)
                for (int j = 0; j < m; ++j) R[i * m + j] -= f * R[k * m + j];
        }
        const double inv = 1.0 / M[i * n + i];
        for (int j = 0; j < m; ++j) R[i * m + j] *= inv;
    }
}

/* Solve M x = b in place for one vector b with the factors of vt_lu_factor. */
static void vt_lu_solve_vec(int n, const double *M, const int *piv, double *b)
{
    vt_lu_solve_many(n, M, piv, b, 1);
}

/* Cholesky L L' = M in place (n x n, row-major): L in the lower triangle, the upper one
 * set to 0 (BLAS reads the full square); 0 if M is positive definite, -1 if not. */
static int vt_chol_factor(int n, double *L)
{
    for (int j = 0; j < n; ++j) {
        double d = L[j * n + j];
        for (int k = 0; k < j; ++k) d -= L[j * n + k] * L[j * n + k];
        if (!(d > 0.0)) return -1;
        d = sqrt(d);
        L[j * n + j] = d;
        for (int i = j + 1; i < n; ++i) {
            double s = L[i * n + j];
            for (int k = 0; k < j; ++k) s -= L[i * n + k] * L[j * n + k];
            L[i * n + j] = s / d;
        }
        for (int i = 0; i < j; ++i) L[i * n + j] = 0.0;
    }
    return 0;
}

/* Solve L L' x = r in place for ncol right-hand sides stored as the rows of X
 * (ncol x n), with L from vt_chol_factor. */
static void vt_chol_solve_rows(int n, const double *L, double *X, int ncol)
{
    for (int c = 0; c < ncol; ++c) {
        double *x = X + (long)c * n;
        for (int i = 0; i < n; ++i) {
            double s = x[i];
            for (int k = 0; k < i; ++k) s -= L[i * n + k] * x[k];
            x[i] = s / L[i * n + i];
        }
        for (int i = n - 1; i >= 0; --i) {
            double s = x[i];
            for (int k = i + 1; k < n; ++k) s -= L[k * n + i] * x[k];
            x[i] = s / L[i * n + i];
        }
    }
}

typedef void (*vt_body_t)(void *ctx, long lo, long hi, int worker);

typedef struct {
    vt_body_t body;
    void *ctx;
    long lo, hi;
    int worker;
} vt_task;

static void *vt_run_task(void *arg)
{
    vt_task *t = (vt_task *)arg;
    int prev = vt_blas_serial();
    t->body(t->ctx, t->lo, t->hi, t->worker);
    vt_blas_restore(prev);
    return 0;
}

/* body over [0, n) split into contiguous ranges, one per worker; returns the number of
 * workers used (the ranges of workers that could not be started run on the caller). */
static int vt_parallel(long n, vt_body_t body, void *ctx, int workers)
{
    int w = workers;
    if (w > n) w = (int)n;
    if (w < 1) w = 1;
    vt_task tasks[64];
    pthread_t tid[64];
    int started[64];
    if (w > 64) w = 64;
    for (int i = 0; i < w; ++i) {
        tasks[i].body = body; tasks[i].ctx = ctx; tasks[i].worker = i;
        tasks[i].lo = n * i / w; tasks[i].hi = n * (i + 1) / w;
        started[i] = 0;
    }
    for (int i = 1; i < w; ++i) started[i] = pthread_create(&tid[i], 0, vt_run_task, &tasks[i]) == 0;
    vt_run_task(&tasks[0]);
    for (int i = 1; i < w; ++i) {
        if (started[i]) pthread_join(tid[i], 0);
        else vt_run_task(&tasks[i]);
    }
    return w;
}

#endif
