/*
 * Compiled per-row kernels of the two-view core (module tri_node.triangulation._kernel).
 *
 * The numpy code in _polynomial.py, _core.py and _result.py is the reference: every function
 * here performs, row by row, the same IEEE operations in the same order as the numpy
 * expressions it replaces (no fused multiply-add: the module is built with
 * -ffp-contract=off), so a row it finishes is bit-identical to the numpy answer. Rows it
 * cannot finish on the certified fast path are flagged and the caller gives them to numpy.
 *
 * Arguments are contiguous float64 (or uint8) buffers; the Python wrapper (_accel.py) checks
 * their shapes, this file checks their byte lengths. The GIL is released while rows run.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <float.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* Row status written by polynomial(). */
enum { ROW_DONE = 0, ROW_UNUSABLE = 1, ROW_FALLBACK = 2 };

#define EPS DBL_EPSILON
#define AT_EPIPOLE (16.0 * EPS)
#define NEWTON_STEPS 3
/* Rows per stage: the per-row temporaries of a chunk stay in L1. */
#define CHUNK 128

/*
 * On x86-64 with GCC, the row loops are compiled for AVX-512 (x86-64-v4), AVX2 (v3) and SSE4.2
 * (v2) as well as the baseline, chosen at load time (ifunc). Only the vector width differs: no
 * FMA (-ffp-contract=off), the same IEEE operations, so every variant gives the same bits.
 * TRI_NODE_NO_CLONES builds one variant only, for the -march given (test_kernel.py compiles
 * the baseline and v2 that way and compares them with the variant the CPU picks).
 */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__) &&   \
    !defined(TRI_NODE_NO_CLONES)
#define ROW_LOOPS                                                                          \
    __attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "arch=x86-64-v2", "default")))
#else
#define ROW_LOOPS
#endif

/* Finite test that vectorises (NaN compares false). */
#define FINITE(x) (fabs(x) <= DBL_MAX)

/* Inlined into each caller: its loops are compiled (and vectorised) in the caller's clone. */
#if defined(__GNUC__)
#define ALWAYS_INLINE static inline __attribute__((always_inline))
#else
#define ALWAYS_INLINE static inline
#endif

/*
 * Whether pixel (u, v) is near the finite epipole of its image, where near = 4 |e_z| and
 * bound = |e_x| + |e_y| (_near_epipole): then F x is formed from the offsets x - e.
 */
ALWAYS_INLINE int64_t near_epipole(double near, double bound, double u, double v)
{
    return near * ((fabs(u) + fabs(v)) + 1.0) >= bound;
}

/*
 * The Polynomial method's certified fast path and the ray intersection, CHUNK rows at a time.
 * Each stage is a branch-free loop over the rows of the chunk (both sides of every numpy
 * np.where are computed and one is selected), so the compiler can run rows side by side in
 * SIMD lanes; the arithmetic of each row is exactly the numpy code's (see the file comment).
 *
 * Image A is the one whose point carries the pencil parameter: image 0 unless `swap`
 * (correct_columns); then F is transposed and the roles of the epipoles exchange (_solve).
 *
 * Pixels and points are by columns: row i is (cu0[i], cv0[i]) and (cu1[i], cv1[i]), its point
 * X[i], X[CHUNK + i], X[2 * CHUNK + i], X[3 * CHUNK + i]. Columns, 64-bit flags and the status
 * bytes written after the last stage keep the vector loops free of shuffles and of mixed
 * element widths: a quarter less time than pairs, rows of X, int flags and bytes stored inside
 * stage 4, with the same bits (docs/BENCHMARKS.md, item 14 of *What changed*).
 *
 * The square roots and divisions of a row form long dependent chains (stage 1a's distances,
 * the Newton steps, stage 3a's certificate): those stages are loops of their own, and the
 * Newton steps run four rows side by side, so that the core has independent work while a
 * chain waits (item 16; each the same operations on each row, so the same bits).
 */
ALWAYS_INLINE void
polynomial_rows(const double *restrict F, const double *restrict e0, const double *restrict e1,
                const double *restrict P0, const double *restrict P1, const double *restrict cu0,
                const double *restrict cv0, const double *restrict cu1,
                const double *restrict cv1, int n, double *restrict X, uint8_t *restrict status,
                const int near_any)
{
    double cA[CHUNK], sA[CHUNK], fA[CHUNK], al0[CHUNK], al1[CHUNK], be0[CHUNK], be1[CHUNK];
    double cc[CHUNK], dd[CHUNK], a2[CHUNK], a1[CHUNK], a0[CHUNK], tt[CHUNK], st[CHUNK];
    double r[7][CHUNK];
    double uA[CHUNK], vA[CHUNK], uB[CHUNK], vB[CHUNK];
    int64_t swap[CHUNK], unusable[CHUNK], fast[CHUNK];
    const double Ft[9] = {F[0], F[3], F[6], F[1], F[4], F[7], F[2], F[5], F[8]};
    const double q0x = e0[0] / e0[2], q0y = e0[1] / e0[2];
    const double q1x = e1[0] / e1[2], q1y = e1[1] / e1[2];
    const double bound0 = fabs(e0[0]) + fabs(e0[1]);
    const double bound1 = fabs(e1[0]) + fabs(e1[1]);
    const double az0 = fabs(e0[2]), az1 = fabs(e1[2]);
    const double near0 = 4.0 * az0, near1 = 4.0 * az1;

    /* Stage 1a: the distances to the epipoles, which image is A, 1 / rho of image A (square
     * roots and a division: a loop of their own, so that the core overlaps more rows). */
    for (int i = 0; i < n; ++i) {
        double u0 = cu0[i], v0 = cv0[i], u1 = cu1[i], v1 = cv1[i];
        int64_t finite = FINITE(u0) & FINITE(v0) & FINITE(u1) & FINITE(v1);
        double ex0 = e0[0] - e0[2] * u0;
        double ey0 = e0[1] - e0[2] * v0;
        double ex1 = e1[0] - e1[2] * u1;
        double ey1 = e1[1] - e1[2] * v1;
        double rho0 = sqrt(ex0 * ex0 + ey0 * ey0);
        double rho1 = sqrt(ex1 * ex1 + ey1 * ey1);
        int64_t at0 = rho0 <= AT_EPIPOLE * (bound0 + az0 * (fabs(u0) + fabs(v0)));
        int64_t at1 = rho1 <= AT_EPIPOLE * (bound1 + az1 * (fabs(u1) + fabs(v1)));
        unusable[i] = (!finite) | (at0 & at1);
        int64_t sw = az0 * rho1 > az1 * rho0;
        swap[i] = sw;
        tt[i] = 1.0 / (sw ? rho1 : rho0); /* tt: free until stage 1b's end */
    }

    /* Stage 1b: the canonical form of every row and the coefficients of r(t) (the offsets
     * from the epipoles computed again, as in stage 1a: cheaper than storing them). */
    for (int i = 0; i < n; ++i) {
        double u0 = cu0[i], v0 = cv0[i], u1 = cu1[i], v1 = cv1[i];
        double ex0 = e0[0] - e0[2] * u0;
        double ey0 = e0[1] - e0[2] * v0;
        double ex1 = e1[0] - e1[2] * u1;
        double ey1 = e1[1] - e1[2] * v1;
        int64_t sw = swap[i];
        /* Select image A and B. */
        double ua = sw ? u1 : u0, va = sw ? v1 : v0, ub = sw ? u0 : u1, vb = sw ? v0 : v1;
        double exA = sw ? ex1 : ex0, eyA = sw ? ey1 : ey0;
        double ezA = sw ? e1[2] : e0[2];
        double F00 = sw ? Ft[0] : F[0], F01 = sw ? Ft[1] : F[1], F02 = sw ? Ft[2] : F[2];
        double F10 = sw ? Ft[3] : F[3], F11 = sw ? Ft[4] : F[4], F12 = sw ? Ft[5] : F[5];
        double F20 = sw ? Ft[6] : F[6], F21 = sw ? Ft[7] : F[7], F22 = sw ? Ft[8] : F[8];
        uA[i] = ua;
        vA[i] = va;
        uB[i] = ub;
        vB[i] = vb;
        double inv = tt[i];
        double ca = exA * inv;
        double sa = -eyA * inv;
        double f = ezA * inv;
        double l0 = F00 * sa + F01 * ca;
        double l1 = F10 * sa + F11 * ca;
        double b0 = (F00 * ua + F01 * va) + F02;
        double b1 = (F10 * ua + F11 * va) + F12;
        double b2 = (F20 * ua + F21 * va) + F22;
        /* Near a finite epipole, F x = F (x - e) from the offsets (_near_epipole). near_any is
         * a constant (polynomial_chunk): a chunk with no row near skips this (two divisions). */
        if (near_any) {
            int64_t nearA = near_epipole(sw ? near1 : near0, sw ? bound1 : bound0, ua, va);
            double dAx = -exA / ezA;
            double dAy = -eyA / ezA;
            b0 = nearA ? F00 * dAx + F01 * dAy : b0;
            b1 = nearA ? F10 * dAx + F11 * dAy : b1;
            b2 = nearA ? F20 * dAx + F21 * dAy : b2;
        }
        double c = ((F20 * sa + F21 * ca) + l0 * ub) + l1 * vb;
        double d = (b2 + b0 * ub) + b1 * vb;
        if (near_any) { /* likewise */
            int64_t nearB = near_epipole(sw ? near0 : near1, sw ? bound0 : bound1, ub, vb);
            double dBx = ub - (sw ? q0x : q1x);
            double dBy = vb - (sw ? q0y : q1y);
            c = nearB ? l0 * dBx + l1 * dBy : c;
            d = nearB ? b0 * dBx + b1 * dBy : d;
        }
        double A2 = l0 * l0 + l1 * l1;
        double A1 = 2.0 * (l0 * b0 + l1 * b1);
        double A0 = b0 * b0 + b1 * b1;
        cA[i] = ca;
        sA[i] = sa;
        fA[i] = f;
        al0[i] = l0;
        al1[i] = l1;
        be0[i] = b0;
        be1[i] = b1;
        cc[i] = c;
        dd[i] = d;
        a2[i] = A2;
        a1[i] = A1;
        a0[i] = A0;
        /* r(t) of eq. 7, descending (_poly_r). */
        double q1 = (0.5 * c) * A1 - d * A2;
        double q0 = c * A0 - (0.5 * d) * A1;
        double h2 = c * q1;
        double h1 = c * q0 + d * q1;
        double h0 = d * q0;
        double f2 = f * f;
        double f4 = f2 * f2;
        r[0][i] = f4 * h2;
        r[1][i] = A2 * A2 + f4 * h1;
        r[2][i] = ((2.0 * A2) * A1 + f4 * h0) + (2.0 * f2) * h2;
        r[3][i] = (A1 * A1 + (2.0 * A2) * A0) + (2.0 * f2) * h1;
        r[4][i] = ((2.0 * A1) * A0 + (2.0 * f2) * h0) + h2;
        r[5][i] = A0 * A0 + h1;
        r[6][i] = h0;
        /* The linearised cost's minimiser starts Newton (_minimise_l2). */
        double t = (-c * d) / (A0 + c * c);
        tt[i] = FINITE(t) ? t : 0.0;
    }

    /* Stage 2: Newton's method on r, over the whole chunk (a fixed trip count vectorises
     * without a scalar remainder; the padding rows compute NaN that is never read). */
    for (int i = n; i < CHUNK; ++i) {
        for (int k = 0; k < 7; ++k)
            r[k][i] = 0.0;
        tt[i] = 0.0;
    }
    /* NEWTON_WAYS rows side by side (i, i + CHUNK / NEWTON_WAYS, ...): each Newton step is a
     * chain of dependent multiplications, additions and a division, so independent chains in
     * one iteration keep more of the vector units busy (the same operations on each row). */
    enum { NEWTON_WAYS = 4, WAY = CHUNK / NEWTON_WAYS };
    for (int i = 0; i < WAY; ++i) {
        double t[NEWTON_WAYS], step[NEWTON_WAYS];
#pragma GCC unroll 4
        for (int w = 0; w < NEWTON_WAYS; ++w) {
            t[w] = tt[i + w * WAY];
            step[w] = 0.0;
        }
        for (int it = 0; it < NEWTON_STEPS; ++it) {
#pragma GCC unroll 4
            for (int w = 0; w < NEWTON_WAYS; ++w) {
                const int k = i + w * WAY;
                double dp = r[0][k];
                double p = r[0][k] * t[w] + r[1][k];
                dp = dp * t[w] + p;
                p = p * t[w] + r[2][k];
                dp = dp * t[w] + p;
                p = p * t[w] + r[3][k];
                dp = dp * t[w] + p;
                p = p * t[w] + r[4][k];
                dp = dp * t[w] + p;
                p = p * t[w] + r[5][k];
                dp = dp * t[w] + p;
                p = p * t[w] + r[6][k];
                step[w] = p / dp;
                t[w] = t[w] - step[w];
            }
        }
#pragma GCC unroll 4
        for (int w = 0; w < NEWTON_WAYS; ++w) {
            st[i + w * WAY] = step[w];
            tt[i + w * WAY] = t[w];
        }
    }

    /* Stage 3a: the certificate, in a loop of its own (a long dependent chain a row: short
     * iterations let the core overlap more rows). */
    for (int i = 0; i < n; ++i) {
        double t = tt[i], c = cc[i], d = dd[i], f = fA[i];
        int64_t settled = fabs(st[i]) <= 1e-9 * (fabs(t) + 1e-3);
        /* s(t*) of eq. 5 (_cost_l2), NaN -> inf. */
        double k = c * t + d;
        double ft = f * t;
        double s = (t * t) / (1.0 + ft * ft) + (k * k) / ((a2[i] * t + a1[i]) * t + a0[i]);
        s = (s == s) ? s : INFINITY;
        /* One root of r in |t| <= T (_certify). */
        double room = 1.0 - (f * f) * s;
        double T = sqrt(s / room);
        double power = T;
        double bound = 0.0 + (2.0 * fabs(r[4][i])) * power;
        power = power * T;
        bound = bound + (3.0 * fabs(r[3][i])) * power;
        power = power * T;
        bound = bound + (4.0 * fabs(r[2][i])) * power;
        power = power * T;
        bound = bound + (5.0 * fabs(r[1][i])) * power;
        power = power * T;
        bound = bound + (6.0 * fabs(r[0][i])) * power;
        int64_t certified = (room > 1e-9) & FINITE(bound) &
                        (fabs(r[5][i]) * (1.0 - 64.0 * EPS) > bound * (1.0 + 1e-6));
        fast[i] = certified & settled;
    }

    /* Stage 3b: corrected points (feet of the perpendiculars, _foot_a, then image B's). */
    for (int i = 0; i < n; ++i) {
        double t = tt[i], c = cc[i], d = dd[i], f = fA[i];
        double k = c * t + d;
        double ft = f * t;
        double den = 1.0 / (1.0 + ft * ft);
        double qA = t * den;
        double pA = ft * qA;
        double l0 = al0[i] * t + be0[i];
        double l1 = al1[i] * t + be1[i];
        double w = -k / (l0 * l0 + l1 * l1);
        w = FINITE(w) ? w : 0.0;
        double ca = cA[i], sa = sA[i];
        double ua = (uA[i] + ca * pA) + sa * qA;
        double va = (vA[i] - sa * pA) + ca * qA;
        double ub = uB[i] + w * l0;
        double vb = vB[i] + w * l1;
        int64_t sw = swap[i];
        uA[i] = sw ? ub : ua; /* from here on: image 0 and image 1 again */
        vA[i] = sw ? vb : va;
        uB[i] = sw ? ua : ub;
        vB[i] = sw ? va : vb;
        swap[i] = fast[i];
    }

    /* Stage 4: ray intersection (intersect_corrected). */
    for (int i = 0; i < n; ++i) {
        double u0 = uA[i], v0 = vA[i], u1 = uB[i], v1 = vB[i];
        double lx = (F[0] * u0 + F[1] * v0) + F[2];
        double ly = (F[3] * u0 + F[4] * v0) + F[5];
        double k3 = lx * v1 - ly * u1;
        /* Planes of the ray of x0 (p, q) and of the perpendicular through x1 (r). */
        double p0 = u0 * P0[8] - P0[0], p1 = u0 * P0[9] - P0[1];
        double p2 = u0 * P0[10] - P0[2], p3 = u0 * P0[11] - P0[3];
        double q0 = v0 * P0[8] - P0[4], q1 = v0 * P0[9] - P0[5];
        double q2 = v0 * P0[10] - P0[6], q3 = v0 * P0[11] - P0[7];
        double r0 = k3 * P1[8] + (ly * P1[0] - lx * P1[4]);
        double r1 = k3 * P1[9] + (ly * P1[1] - lx * P1[5]);
        double r2 = k3 * P1[10] + (ly * P1[2] - lx * P1[6]);
        double r3 = k3 * P1[11] + (ly * P1[3] - lx * P1[7]);
        double m01 = p0 * q1 - p1 * q0;
        double m02 = p0 * q2 - p2 * q0;
        double m03 = p0 * q3 - p3 * q0;
        double m12 = p1 * q2 - p2 * q1;
        double m13 = p1 * q3 - p3 * q1;
        double m23 = p2 * q3 - p3 * q2;
        int64_t nondegenerate = lx * lx + ly * ly > 1e-24 * ((u0 * u0 + v0 * v0) + 1.0);
        X[i] = (r1 * m23 - r2 * m13) + r3 * m12;
        X[CHUNK + i] = (r2 * m03 - r0 * m23) - r3 * m02;
        X[2 * CHUNK + i] = (r0 * m13 - r1 * m03) + r3 * m01;
        X[3 * CHUNK + i] = (r1 * m02 - r0 * m12) - r2 * m01;
        swap[i] = swap[i] & nondegenerate; /* done */
    }
    for (int i = 0; i < n; ++i) {
        /* ROW_UNUSABLE = 1, ROW_DONE = 0, ROW_FALLBACK = 2. */
        int64_t bad = unusable[i];
        status[i] = (uint8_t)(bad | ((1 - bad) * (2 - 2 * swap[i])));
        if (bad)
            X[i] = X[CHUNK + i] = X[2 * CHUNK + i] = X[3 * CHUNK + i] = NAN;
    }
}

/*
 * polynomial_rows for a chunk, compiled twice: image A's near-epipole offsets (two divisions a
 * row) only where some row of the chunk may be near an epipole. A row is near (nearA) only if
 * its pixel in image 0 or in image 1 passes that image's test, so a chunk where no pixel does
 * has no such row and both versions give the same bits; the far-epipole rig (the usual stereo
 * pair) never needs them.
 */
ROW_LOOPS static void polynomial_chunk(const double *restrict F, const double *restrict e0,
                                       const double *restrict e1, const double *restrict P0,
                                       const double *restrict P1, const double *restrict cu0,
                                       const double *restrict cv0, const double *restrict cu1,
                                       const double *restrict cv1, int n, double *restrict X,
                                       uint8_t *restrict status)
{
    const double bound0 = fabs(e0[0]) + fabs(e0[1]), bound1 = fabs(e1[0]) + fabs(e1[1]);
    const double near0 = 4.0 * fabs(e0[2]), near1 = 4.0 * fabs(e1[2]);
    int64_t near_any = 0;
    for (int i = 0; i < n; ++i)
        near_any |= near_epipole(near0, bound0, cu0[i], cv0[i]) |
                    near_epipole(near1, bound1, cu1[i], cv1[i]);
    if (near_any)
        polynomial_rows(F, e0, e1, P0, P1, cu0, cv0, cu1, cv1, n, X, status, 1);
    else
        polynomial_rows(F, e0, e1, P0, P1, cu0, cv0, cu1, cv1, n, X, status, 0);
}

/* ---- Splitting rows over threads -------------------------------------------------------- */

typedef void (*range_fn)(void *ctx, Py_ssize_t lo, Py_ssize_t hi);

#define MAX_THREADS 8

/*
 * A pool of worker threads, started on first use and kept: a call hands rows to threads that
 * are already running instead of starting (and joining) new ones, which on a virtual machine
 * costs about as much as a few thousand rows. Workers never touch Python objects and hold no
 * GIL. A task that no worker has picked up yet when its owner waits for it is taken back and
 * run by the owner, so waiting never queues behind other work.
 */
typedef struct task {
    range_fn fn;
    void *ctx;
    Py_ssize_t lo, hi;
    long long spin_ns; /* how long the worker that ran it polls for the next task */
    int started, done;
    unsigned generation; /* pool generation at submission (a fork starts a new one) */
    struct task *next;
} task;

/*
 * Waking a sleeping thread costs tens of microseconds on a virtual machine (its vCPU has to be
 * scheduled again), so a worker that ran out of tasks, and an owner waiting for its task, poll
 * for up to SPIN_NS before they sleep: back-to-back calls (the two kernels of one frame, frames
 * in a tight loop) then find each other awake.
 */
#define SPIN_NS 200000

/*
 * A background job (records_start) is usually one of a stream, one a frame (the replay): the
 * next comes a frame's worth of the caller's Python later, which is longer than SPIN_NS. The
 * worker that ran one polls for JOB_SPIN_NS instead, so that the next finds it awake.
 */
#define JOB_SPIN_NS 1000000

#if !defined(_WIN32)
#include <pthread.h>
#include <time.h>

static pthread_mutex_t pool_lock = PTHREAD_MUTEX_INITIALIZER;
static pthread_cond_t pool_work = PTHREAD_COND_INITIALIZER;
static pthread_cond_t pool_done = PTHREAD_COND_INITIALIZER;
static task *queue_head, *queue_tail;
static int pool_workers;
static unsigned pool_generation;

static long long now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (long long)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static void cpu_relax(void)
{
#if defined(__x86_64__) || defined(__i386__)
    __builtin_ia32_pause();
#endif
}

/* Poll *flag (a pointer or int read atomically) until it is non-zero or `ns` passed. */
#define SPIN_UNTIL(expr, ns)                                                               \
    do {                                                                                   \
        long long spin_end = now_ns() + (ns);                                              \
        for (int spin_i = 1; !(expr); ++spin_i) {                                          \
            cpu_relax();                                                                   \
            if ((spin_i & 63) == 0 && now_ns() > spin_end)                                 \
                break;                                                                     \
        }                                                                                  \
    } while (0)

static int pool_sleepers; /* workers blocked on pool_work */

static void *worker_main(void *arg)
{
    (void)arg;
    long long spin_ns = SPIN_NS;
    pthread_mutex_lock(&pool_lock);
    for (;;) {
        if (queue_head == NULL) {
            pthread_mutex_unlock(&pool_lock);
            SPIN_UNTIL(__atomic_load_n(&queue_head, __ATOMIC_ACQUIRE) != NULL, spin_ns);
            pthread_mutex_lock(&pool_lock);
            while (queue_head == NULL) {
                ++pool_sleepers;
                pthread_cond_wait(&pool_work, &pool_lock);
                --pool_sleepers;
            }
        }
        task *t = queue_head;
        queue_head = t->next;
        if (queue_head == NULL)
            queue_tail = NULL;
        t->started = 1;
        spin_ns = t->spin_ns;
        pthread_mutex_unlock(&pool_lock);
        t->fn(t->ctx, t->lo, t->hi);
        pthread_mutex_lock(&pool_lock);
        __atomic_store_n(&t->done, 1, __ATOMIC_RELEASE);
        pthread_cond_broadcast(&pool_done);
    }
    return NULL;
}

/* In a forked child only the forking thread exists: forget the parent's workers and queue. */
static void pool_after_fork(void)
{
    pthread_mutex_init(&pool_lock, NULL);
    pthread_cond_init(&pool_work, NULL);
    pthread_cond_init(&pool_done, NULL);
    queue_head = queue_tail = NULL;
    pool_workers = pool_sleepers = 0;
    ++pool_generation;
}

/* Queue t for one of `workers` threads (started if fewer run); 0 if none could be started. */
static int pool_submit(task *t, int workers)
{
    if (workers > MAX_THREADS - 1)
        workers = MAX_THREADS - 1;
    pthread_mutex_lock(&pool_lock);
    while (pool_workers < workers) {
        pthread_t id;
        pthread_attr_t attr;
        int ok = pthread_attr_init(&attr) == 0;
        ok = ok && pthread_attr_setdetachstate(&attr, PTHREAD_CREATE_DETACHED) == 0 &&
             pthread_create(&id, &attr, worker_main, NULL) == 0;
        pthread_attr_destroy(&attr);
        if (!ok)
            break;
        ++pool_workers;
    }
    if (pool_workers == 0) {
        pthread_mutex_unlock(&pool_lock);
        return 0;
    }
    t->started = t->done = 0;
    t->generation = pool_generation;
    t->next = NULL;
    if (queue_tail != NULL)
        queue_tail->next = t;
    else
        queue_head = t;
    queue_tail = t;
    if (pool_sleepers > 0)
        pthread_cond_signal(&pool_work);
    pthread_mutex_unlock(&pool_lock);
    return 1;
}

/* Wait until t has run; run it here if no worker has started it (or a fork lost it). */
static void pool_wait(task *t)
{
    pthread_mutex_lock(&pool_lock);
    int run_here = 0;
    if (t->generation != pool_generation) {
        run_here = !t->done; /* submitted before a fork: its worker is gone */
    } else if (!t->started) {
        task **link = &queue_head;
        task *previous = NULL;
        while (*link != NULL && *link != t) {
            previous = *link;
            link = &(*link)->next;
        }
        if (*link == t) {
            *link = t->next;
            if (queue_tail == t)
                queue_tail = previous;
            run_here = 1;
        }
    }
    if (!run_here && !t->done) {
        pthread_mutex_unlock(&pool_lock);
        SPIN_UNTIL(__atomic_load_n(&t->done, __ATOMIC_ACQUIRE), SPIN_NS);
        pthread_mutex_lock(&pool_lock);
        while (!t->done)
            pthread_cond_wait(&pool_done, &pool_lock);
    }
    pthread_mutex_unlock(&pool_lock);
    if (run_here) {
        t->fn(t->ctx, t->lo, t->hi);
        t->done = 1;
    }
}

static int pool_init(void) { return pthread_atfork(NULL, NULL, pool_after_fork) == 0; }
#else
static int pool_submit(task *t, int workers)
{
    (void)t;
    (void)workers;
    return 0;
}
static void pool_wait(task *t) { (void)t; }
static int pool_init(void) { return 1; }
static unsigned pool_generation;
#endif

/*
 * fn over [0, n) in `threads` contiguous ranges (multiples of CHUNK rows), the calling thread
 * taking the first and the pool the others. Rows are independent, so the result does not
 * depend on the split. A range no worker can take runs on the calling thread.
 */
static void parallel_rows(range_fn fn, void *ctx, Py_ssize_t n, int threads)
{
    if (threads > MAX_THREADS)
        threads = MAX_THREADS;
    Py_ssize_t chunks = (n + CHUNK - 1) / CHUNK;
    if (threads > chunks)
        threads = (int)chunks;
    if (threads <= 1) {
        fn(ctx, 0, n);
        return;
    }
    task tasks[MAX_THREADS];
    int queued[MAX_THREADS] = {0};
    Py_ssize_t per = (chunks + threads - 1) / threads * CHUNK;
    for (int k = 0; k < threads; ++k) {
        tasks[k].fn = fn;
        tasks[k].ctx = ctx;
        tasks[k].spin_ns = SPIN_NS;
        tasks[k].lo = k * per < n ? k * per : n;
        tasks[k].hi = (k + 1) * per < n ? (k + 1) * per : n;
    }
    for (int k = 1; k < threads; ++k)
        queued[k] = pool_submit(&tasks[k], threads - 1);
    fn(ctx, tasks[0].lo, tasks[0].hi);
    for (int k = 1; k < threads; ++k) {
        if (queued[k])
            pool_wait(&tasks[k]);
        else
            fn(ctx, tasks[k].lo, tasks[k].hi);
    }
}

typedef struct {
    const double *F, *e0, *e1, *P0, *P1, *x0, *x1;
    double *X;
    uint8_t *status;
} polynomial_args;

static void polynomial_range(void *ctx, Py_ssize_t lo, Py_ssize_t hi)
{
    const polynomial_args *a = ctx;
    double cols[4 * CHUNK], px[4][CHUNK];
    for (Py_ssize_t start = lo; start < hi; start += CHUNK) {
        int m = (int)(hi - start < CHUNK ? hi - start : CHUNK);
        const double *x0 = a->x0 + 2 * start, *x1 = a->x1 + 2 * start;
        for (int i = 0; i < m; ++i) {
            px[0][i] = x0[2 * i];
            px[1][i] = x0[2 * i + 1];
            px[2][i] = x1[2 * i];
            px[3][i] = x1[2 * i + 1];
        }
        polynomial_chunk(a->F, a->e0, a->e1, a->P0, a->P1, px[0], px[1], px[2], px[3], m, cols,
                         a->status + start);
        double *X = a->X + 4 * start;
        for (int i = 0; i < m; ++i)
            for (int k = 0; k < 4; ++k)
                X[4 * i + k] = cols[k * CHUNK + i];
    }
}

/*
 * One row of the derived fields' first stage (build_result): the unit row h of X (unit norm,
 * deterministic sign); returns good | valid << 1 (good: finite and non-zero).
 */
ALWAYS_INLINE int64_t unit_row(double x, double y, double z, double w, double h[4])
{
    const double inv_tol = 1.0 / 1e-12;
    double norm = sqrt(((x * x + y * y) + z * z) + w * w);
    double scale = copysign(1.0 / norm, w);
    int64_t good = FINITE(scale) & (norm > 0);
    int64_t is_valid = good & (fabs(w) * inv_tol > norm);
    h[0] = x * scale;
    h[1] = y * scale;
    h[2] = z * scale;
    h[3] = w * scale;
    return good | (is_valid << 1);
}

/*
 * One row of the second stage (Triangulation.reprojection_error, in_front) for the unit row
 * X0..X3 and the pixels p0, p1: the reprojection error into *e; returns whether the point is
 * in front of both cameras (facts as for finish()).
 */
ALWAYS_INLINE int64_t reproject_row(const double *P0, const double *P1, const double *facts,
                                    double X0, double X1, double X2, double X3, double pu0,
                                    double pv0, double pu1, double pv1, double *e)
{
    double a0 = ((P0[0] * X0 + P0[1] * X1) + P0[2] * X2) + P0[3] * X3;
    double a1 = ((P0[4] * X0 + P0[5] * X1) + P0[6] * X2) + P0[7] * X3;
    double a2 = ((P0[8] * X0 + P0[9] * X1) + P0[10] * X2) + P0[11] * X3;
    double b0 = ((P1[0] * X0 + P1[1] * X1) + P1[2] * X2) + P1[3] * X3;
    double b1 = ((P1[4] * X0 + P1[5] * X1) + P1[6] * X2) + P1[7] * X3;
    double b2 = ((P1[8] * X0 + P1[9] * X1) + P1[10] * X2) + P1[11] * X3;
    double du0 = a0 / a2 - pu0, dv0 = a1 / a2 - pv0;
    double du1 = b0 / b2 - pu1, dv1 = b1 / b2 - pv1;
    double sq0 = du0 * du0 + dv0 * dv0, sq1 = du1 * du1 + dv1 * dv1;
    *e = sqrt((sq0 + sq1) / 2.0);
    return ((facts[0] * a2) * X3 > 1e-12 * facts[2]) & ((facts[1] * b2) * X3 > 1e-12 * facts[3]);
}

/*
 * Derived fields of two-view results (build_result, Triangulation.points,
 * reprojection_error, in_front) for cameras P0, P1 and observations x0, x1.
 */
ROW_LOOPS static void finish_chunk(const double *restrict P0, const double *restrict P1,
                                   const double *restrict facts, const double *restrict x0,
                                   const double *restrict x1, const double *X,
                                   const uint8_t *restrict ok, int n, double *unit,
                                   uint8_t *restrict valid, double *restrict points,
                                   double *restrict error, uint8_t *restrict in_front)
{
    /* Stages over the chunk's rows, as in polynomial_chunk: short loops keep the vectorised
     * code out of register spills. X and unit may be the same array (normalised in place):
     * stage 1 reads every row of X before stage 3 writes unit. */
    double h0[CHUNK], h1[CHUNK], h2[CHUNK], h3[CHUNK], e[CHUNK];
    int code[CHUNK];
    /* Stage 1: unit norm, deterministic sign (build_result). */
    for (int i = 0; i < n; ++i) {
        double h[4];
        const double *Xi = X + 4 * i;
        int c = unit_row(Xi[0], Xi[1], Xi[2], Xi[3], h);
        code[i] = (ok[i] != 0) ? c : 0;
        h0[i] = h[0];
        h1[i] = h[1];
        h2[i] = h[2];
        h3[i] = h[3];
    }
    /* Stage 2: reprojection error and cheirality (Triangulation.reprojection_error, in_front). */
    for (int i = 0; i < n; ++i)
        code[i] |= reproject_row(P0, P1, facts, h0[i], h1[i], h2[i], h3[i], x0[2 * i],
                                 x0[2 * i + 1], x1[2 * i], x1[2 * i + 1], &e[i])
                   << 2;
    /* Stage 3: the outputs, NaN where invalid (rows are rarely invalid: a branch is cheap). */
    for (int i = 0; i < n; ++i) {
        int c = code[i];
        int good = c & 1, is_valid = (c >> 1) & 1;
        valid[i] = (uint8_t)is_valid;
        in_front[i] = (uint8_t)(is_valid & (c >> 2));
        if (good) {
            unit[4 * i] = h0[i];
            unit[4 * i + 1] = h1[i];
            unit[4 * i + 2] = h2[i];
            unit[4 * i + 3] = h3[i];
        } else {
            unit[4 * i] = unit[4 * i + 1] = unit[4 * i + 2] = unit[4 * i + 3] = NAN;
        }
        if (is_valid) {
            points[3 * i] = h0[i] / h3[i];
            points[3 * i + 1] = h1[i] / h3[i];
            points[3 * i + 2] = h2[i] / h3[i];
            error[i] = e[i];
        } else {
            points[3 * i] = points[3 * i + 1] = points[3 * i + 2] = NAN;
            error[i] = NAN;
        }
    }
}

/*
 * finish_chunk for records_chunk: the same IEEE operations for what a record keeps (the point
 * and its error), without the outputs it does not (unit vectors, validity flags) and without
 * finish_chunk's per-row branch, every row with ok set. Writes x, y, z and the error as float32
 * into rec (4 floats a row) and the float64 error into error. Returns m, or the first row that
 * is not valid, not in front of both cameras or without a finite error (rec and error are then
 * partly written). Pixels and X are by columns, as polynomial_chunk reads and writes them.
 */
ROW_LOOPS static int finish_records_chunk(const double *restrict P0, const double *restrict P1,
                                          const double *restrict facts,
                                          const double *restrict cu0, const double *restrict cv0,
                                          const double *restrict cu1, const double *restrict cv1,
                                          const double *restrict X, int m, float *restrict rec,
                                          double *restrict error)
{
    double h0[CHUNK], h1[CHUNK], h2[CHUNK], h3[CHUNK];
    int64_t okay[CHUNK];
    /* Stage 1: unit norm, deterministic sign (finish_chunk's stage 1). */
    for (int i = 0; i < m; ++i) {
        double h[4];
        okay[i] = unit_row(X[i], X[CHUNK + i], X[2 * CHUNK + i], X[3 * CHUNK + i], h) >> 1;
        h0[i] = h[0];
        h1[i] = h[1];
        h2[i] = h[2];
        h3[i] = h[3];
    }
    /* Stage 2: reprojection error and cheirality (finish_chunk's stage 2). */
    for (int i = 0; i < m; ++i) {
        double e;
        int64_t front = reproject_row(P0, P1, facts, h0[i], h1[i], h2[i], h3[i], cu0[i],
                                      cv0[i], cu1[i], cv1[i], &e);
        okay[i] &= front & FINITE(e);
        error[i] = e;
        rec[4 * i + 3] = (float)e;
    }
    /* Stage 3: the Euclidean point (finish_chunk's stage 3 for a valid row), as float32. */
    for (int i = 0; i < m; ++i) {
        rec[4 * i] = (float)(h0[i] / h3[i]);
        rec[4 * i + 1] = (float)(h1[i] / h3[i]);
        rec[4 * i + 2] = (float)(h2[i] / h3[i]);
    }
    int64_t bad = 0;
    for (int i = 0; i < m; ++i)
        bad |= !okay[i];
    if (bad)
        for (int i = 0; i < m; ++i)
            if (!okay[i])
                return i;
    return m;
}

static void finish_rows(const double *P0, const double *P1, const double *facts,
                        const double *x0, const double *x1, const double *X, const uint8_t *ok,
                        Py_ssize_t n, double *unit, uint8_t *valid, double *points,
                        double *error, uint8_t *in_front)
{
    for (Py_ssize_t lo = 0; lo < n; lo += CHUNK) {
        int m = (int)(n - lo < CHUNK ? n - lo : CHUNK);
        finish_chunk(P0, P1, facts, x0 + 2 * lo, x1 + 2 * lo, X + 4 * lo, ok + lo, m,
                     unit + 4 * lo, valid + lo, points + 3 * lo, error + lo, in_front + lo);
    }
}

typedef struct {
    const double *P0, *P1, *facts, *x0, *x1, *X;
    const uint8_t *ok;
    double *unit, *points, *error;
    uint8_t *valid, *in_front;
} finish_args;

static void finish_range(void *ctx, Py_ssize_t lo, Py_ssize_t hi)
{
    const finish_args *a = ctx;
    finish_rows(a->P0, a->P1, a->facts, a->x0 + 2 * lo, a->x1 + 2 * lo, a->X + 4 * lo,
                a->ok + lo, hi - lo, a->unit + 4 * lo, a->valid + lo, a->points + 3 * lo,
                a->error + lo, a->in_front + lo);
}

/*
 * Whether a buffer holds native float64 or float32 values: format "d" / "f", maybe after "@",
 * "=" or the host's own byte-order mark (numpy writes "=f" for an unaligned native array and
 * "<f" for an explicitly little-endian one, e.g. a PointField's type).
 */
static int native_float(const Py_buffer *b)
{
    const char *f = b->format;
    if (f == NULL)
        return 0;
    const uint16_t one = 1;
    char own = *(const char *)&one ? '<' : '>';
    if (*f == '@' || *f == '=' || *f == own)
        ++f;
    return (b->itemsize == 8 && !strcmp(f, "d")) || (b->itemsize == 4 && !strcmp(f, "f"));
}

/* Pixel rows of records(): (u, v) pairs of float64 or float32, `stride` bytes apart. */
typedef struct {
    const char *p;
    Py_ssize_t stride;
    int single; /* float32 */
} pixel_rows;

/*
 * Rows lo .. lo + m of `r` as float64 columns u and v (float32 widened, which is exact: the
 * same values as numpy's cast, so the same bits downstream).
 */
ROW_LOOPS static void pixel_chunk(pixel_rows r, Py_ssize_t lo, int m, double *restrict u,
                                  double *restrict v)
{
    const char *p = r.p + lo * r.stride;
    if (r.single) {
        for (int i = 0; i < m; ++i) {
            float f[2];
            memcpy(f, p + i * r.stride, sizeof f);
            u[i] = f[0];
            v[i] = f[1];
        }
    } else {
        for (int i = 0; i < m; ++i) {
            double d[2];
            memcpy(d, p + i * r.stride, sizeof d);
            u[i] = d[0];
            v[i] = d[1];
        }
    }
}

/*
 * One chunk of records_rows: m rows of float64 pixel columns u0, v0, u1, v1. Returns m, or the first row
 * that needs the general path (then out and error are partly written). The checks are
 * branch-free scans of the chunk; only a chunk that fails one looks for the row.
 */
/* Bytes of the input records copied into each output record: the carried fields. */
typedef struct {
    const char *src;        /* the first input record */
    Py_ssize_t stride;      /* bytes from one input record to the next */
    const int64_t *plan;    /* (source offset, output offset, size) per field */
    int fields;             /* number of triples in plan; 0: nothing to carry */
} carry_plan;

ROW_LOOPS static int records_chunk(const double *F, const double *e0, const double *e1,
                                   const double *P0, const double *P1, const double *facts,
                                   const double *restrict u0, const double *restrict v0,
                                   const double *restrict u1, const double *restrict v1, int m,
                                   double max_pixel, char *restrict out, Py_ssize_t itemsize,
                                   double *restrict error, float *restrict error32,
                                   carry_plan carry)
{
    double X[4 * CHUNK];
    float rec[4 * CHUNK];
    uint8_t st[CHUNK];
    int bad = 0;
    for (int i = 0; i < m; ++i)
        bad |= !(fabs(u0[i]) <= max_pixel) | !(fabs(v0[i]) <= max_pixel) |
               !(fabs(u1[i]) <= max_pixel) | !(fabs(v1[i]) <= max_pixel);
    if (bad)
        for (int i = 0; i < m; ++i)
            if (!(fabs(u0[i]) <= max_pixel) || !(fabs(v0[i]) <= max_pixel) ||
                !(fabs(u1[i]) <= max_pixel) || !(fabs(v1[i]) <= max_pixel))
                return i;
    polynomial_chunk(F, e0, e1, P0, P1, u0, v0, u1, v1, m, X, st);
    int pending = 0;
    for (int i = 0; i < m; ++i)
        pending |= st[i];
    if (pending != ROW_DONE)
        for (int i = 0; i < m; ++i)
            if (st[i] != ROW_DONE)
                return i;
    int done = finish_records_chunk(P0, P1, facts, u0, v0, u1, v1, X, m, rec, error);
    if (done < m)
        return done;
    for (int i = 0; i < m; ++i) /* records need not be aligned */
        memcpy(out + i * itemsize, rec + 4 * i, 4 * sizeof(float));
    if (error32 != NULL) /* the records' errors again, packed */
        for (int i = 0; i < m; ++i)
            error32[i] = rec[4 * i + 3];
    for (int f = 0; f < carry.fields; ++f) { /* while the chunk's records are in the cache */
        const int64_t *p = carry.plan + 3 * f;
        const char *src = carry.src + p[0];
        char *dst = out + p[1];
        size_t size = (size_t)p[2];
        for (int i = 0; i < m; ++i)
            memcpy(dst + i * itemsize, src + i * carry.stride, size);
    }
    return m;
}

/*
 * The pipeline's usual frame in one pass: per chunk, polynomial_chunk and finish_chunk as
 * polynomial() and finish() run them, then x, y, z and reprojection_error converted to float32
 * (as numpy's astype does: round to nearest) at offsets 0, 4, 8, 12 of each `itemsize`-byte
 * record of `out`, and the float64 error into `error`. Returns n, or the index of the first row
 * that is implausible (|coordinate| > max_pixel or not finite), not done on the fast path, not
 * in front of both cameras or without a finite error: the caller then takes the general path
 * for the whole frame. So on success every error is finite.
 */
static Py_ssize_t records_rows(const double *F, const double *e0, const double *e1,
                               const double *P0, const double *P1, const double *facts,
                               pixel_rows x0, pixel_rows x1, Py_ssize_t n, double max_pixel,
                               char *out, Py_ssize_t itemsize, double *error, float *error32,
                               carry_plan carry)
{
    double px[4][CHUNK];
    for (Py_ssize_t lo = 0; lo < n; lo += CHUNK) {
        int m = (int)(n - lo < CHUNK ? n - lo : CHUNK);
        pixel_chunk(x0, lo, m, px[0], px[1]);
        pixel_chunk(x1, lo, m, px[2], px[3]);
        carry_plan here = carry;
        here.src += lo * carry.stride;
        int done = records_chunk(F, e0, e1, P0, P1, facts, px[0], px[1], px[2], px[3], m, max_pixel,
                                 out + lo * itemsize, itemsize, error + lo,
                                 error32 == NULL ? NULL : error32 + lo, here);
        if (done < m)
            return lo + done;
    }
    return n;
}

/* *slot = min(*slot, value), safe when several threads store into one slot. */
static void store_min(Py_ssize_t *slot, Py_ssize_t value)
{
#if defined(__GNUC__)
    Py_ssize_t seen = __atomic_load_n(slot, __ATOMIC_RELAXED);
    while (value < seen &&
           !__atomic_compare_exchange_n(slot, &seen, value, 0, __ATOMIC_RELAXED, __ATOMIC_RELAXED))
        ;
#else
    if (value < *slot)
        *slot = value;
#endif
}

typedef struct {
    const double *F, *e0, *e1, *P0, *P1, *facts;
    pixel_rows x0, x1;
    char *out;
    double *error;
    Py_ssize_t n, itemsize, first_bad;
    double max_pixel;
    carry_plan carry;
    /* With sample > 0 and every row done: the sample median of error into *median. */
    Py_ssize_t sample;
    double *median;
    float *error32; /* optional: the errors as float32, packed */
} records_args;

static double sample_median_of(const double *values, Py_ssize_t n, Py_ssize_t max_sample,
                               int *no_memory);

/* Once every row is done: the median of the errors, if asked for (0 if out of memory). */
static int records_median(records_args *a)
{
    if (a->sample <= 0 || a->first_bad != a->n)
        return 1;
    int no_memory = 0;
    *a->median = sample_median_of(a->error, a->n, a->sample, &no_memory);
    return !no_memory;
}

static void records_range(void *ctx, Py_ssize_t lo, Py_ssize_t hi)
{
    records_args *a = ctx;
    pixel_rows x0 = a->x0, x1 = a->x1;
    x0.p += lo * x0.stride;
    x1.p += lo * x1.stride;
    carry_plan carry = a->carry;
    carry.src += lo * carry.stride;
    Py_ssize_t r = records_rows(a->F, a->e0, a->e1, a->P0, a->P1, a->facts, x0, x1, hi - lo,
                                a->max_pixel, a->out + lo * a->itemsize, a->itemsize,
                                a->error + lo, a->error32 == NULL ? NULL : a->error32 + lo,
                                carry);
    if (r < hi - lo)
        store_min(&a->first_bad, lo + r);
}

/* Buffers of records() and records_start(): ten, then src, plan, median and error32 (optional). */
#define RECORDS_BUFFERS 14

static void release_buffers(Py_buffer *b, int count)
{
    for (int i = 0; i < count; ++i)
        PyBuffer_Release(&b[i]); /* a buffer never taken has obj NULL: nothing to do */
}

/*
 * The optional carried fields and median of records(): src (N, S) uint8 input records, plan
 * (K, 3) int64 (source offset, output offset, size) and median (one float64, written when
 * sample > 0 and every row is done). Checks every offset against the record sizes.
 */
static int records_extras(PyObject *src, PyObject *plan, Py_ssize_t sample, PyObject *median,
                          PyObject *error32, Py_buffer b[RECORDS_BUFFERS], records_args *a)
{
    if (error32 != Py_None) {
        if (PyObject_GetBuffer(error32, &b[13], PyBUF_C_CONTIGUOUS | PyBUF_FORMAT |
                                                    PyBUF_WRITABLE) < 0)
            return 0;
        if (b[13].itemsize != 4 || strcmp(b[13].format, "f") != 0 || b[13].len != 4 * a->n) {
            PyErr_SetString(PyExc_ValueError,
                            "records: error32 must be a writable float32 array of N");
            return 0;
        }
        a->error32 = b[13].buf;
    }
    if ((src == Py_None) != (plan == Py_None)) {
        PyErr_SetString(PyExc_ValueError, "records: src and plan go together");
        return 0;
    }
    if (src != Py_None) {
        if (PyObject_GetBuffer(src, &b[10], PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0 ||
            PyObject_GetBuffer(plan, &b[11], PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0)
            return 0;
        Py_buffer *s = &b[10], *p = &b[11];
        int plan_ok = p->itemsize == 8 && (!strcmp(p->format, "q") || !strcmp(p->format, "l")) &&
                      p->ndim == 2 && p->shape[1] == 3;
        if (s->itemsize != 1 || s->ndim != 2 || s->shape[0] != a->n || !plan_ok) {
            PyErr_SetString(PyExc_ValueError,
                            "records: src must be (N, S) uint8 records and plan (K, 3) int64");
            return 0;
        }
        Py_ssize_t stride = s->shape[1];
        const int64_t *t = p->buf;
        for (Py_ssize_t k = 0; k < p->shape[0]; ++k) {
            int64_t from = t[3 * k], to = t[3 * k + 1], size = t[3 * k + 2];
            if (from < 0 || size <= 0 || from + size > stride || to < 16 ||
                to + size > a->itemsize) {
                PyErr_SetString(PyExc_ValueError,
                                "records: a carried field lies outside its input or output "
                                "record, or over x, y, z, reprojection_error");
                return 0;
            }
        }
        carry_plan c = {s->buf, stride, t, (int)p->shape[0]};
        a->carry = c;
    }
    if (sample < 0) {
        PyErr_SetString(PyExc_ValueError, "records: sample must be >= 0");
        return 0;
    }
    if (sample > 0) {
        if (median == Py_None ||
            PyObject_GetBuffer(median, &b[12], PyBUF_C_CONTIGUOUS | PyBUF_FORMAT |
                                                   PyBUF_WRITABLE) < 0)
            goto no_median;
        if (b[12].len != 8 || b[12].itemsize != 8 || strcmp(b[12].format, "d") != 0)
            goto no_median;
        a->sample = sample;
        a->median = b[12].buf;
    }
    return 1;
no_median:
    if (!PyErr_Occurred())
        PyErr_SetString(PyExc_ValueError,
                        "records: a sample needs median, a writable float64 array of 1");
    return 0;
}

/*
 * Parse the arguments of records() and records_start(): ten buffers, max_pixel, then
 * optionally a thread count and the carried fields and median (records_extras). On success
 * the buffers in use are held and `a` points into them; on failure none is held.
 */
static int records_arguments(PyObject *args, Py_buffer b[RECORDS_BUFFERS], records_args *a,
                             int *threads)
{
    PyObject *o[10], *src = Py_None, *plan = Py_None, *median = Py_None, *error32 = Py_None;
    Py_ssize_t sample = 0;
    double max_pixel;
    *threads = 1;
    for (int i = 0; i < RECORDS_BUFFERS; ++i)
        b[i].obj = NULL;
    if (!PyArg_ParseTuple(args, "OOOOOOOOOOd|iOOnOO", &o[0], &o[1], &o[2], &o[3], &o[4],
                          &o[5], &o[6], &o[7], &o[8], &o[9], &max_pixel, threads, &src, &plan,
                          &sample, &median, &error32))
        return 0;
    int got = 0;
    for (; got < 10; ++got) {
        /* out (8) is any writable C-contiguous buffer of records; x0 and x1 (6, 7) are (N, 2)
         * native float64 or float32 arrays whose rows may lie apart (strides (s, itemsize),
         * s >= 2 itemsize); the rest are C-contiguous float64. */
        int pixels = got == 6 || got == 7;
        int flags = (pixels ? PyBUF_STRIDED_RO : PyBUF_C_CONTIGUOUS) |
                    (got == 8 ? 0 : PyBUF_FORMAT) | (got >= 8 ? PyBUF_WRITABLE : 0);
        if (PyObject_GetBuffer(o[got], &b[got], flags) < 0)
            goto fail;
        if (pixels) {
            Py_ssize_t size = b[got].itemsize;
            if (!native_float(&b[got]) || b[got].ndim != 2 || b[got].shape[1] != 2 ||
                b[got].strides[1] != size || b[got].strides[0] < 2 * size) {
                PyErr_SetString(PyExc_ValueError,
                                "records: x0 and x1 must be (N, 2) float64 or float32 arrays "
                                "with rows in order and each row's two values adjacent");
                goto fail;
            }
        } else if (got != 8 && (b[got].itemsize != 8 || strcmp(b[got].format, "d") != 0)) {
            PyErr_SetString(PyExc_ValueError, "records: expected float64 arrays");
            goto fail;
        }
    }
    Py_ssize_t n = b[6].shape[0];
    if (b[0].len != 72 || b[1].len != 24 || b[2].len != 24 || b[3].len != 96 || b[4].len != 96 ||
        b[5].len != 32 || b[7].shape[0] != n || b[9].len != 8 * n || n == 0 ||
        b[8].len % n != 0 || b[8].len / n < 16) {
        PyErr_SetString(PyExc_ValueError, "records: buffers of the wrong size");
        goto fail;
    }
    pixel_rows x0 = {b[6].buf, b[6].strides[0], b[6].itemsize == 4};
    pixel_rows x1 = {b[7].buf, b[7].strides[0], b[7].itemsize == 4};
    records_args r = {b[0].buf, b[1].buf, b[2].buf, b[3].buf, b[4].buf, b[5].buf, x0, x1,
                      b[8].buf, b[9].buf, n, b[8].len / n, n, max_pixel};
    *a = r; /* no carried fields, no median, no float32 errors */
    if (!records_extras(src, plan, sample, median, error32, b, a))
        goto fail;
    return 1;
fail:
    release_buffers(b, RECORDS_BUFFERS);
    return 0;
}

/*
 * records(F, e0, e1, P0, P1, facts, x0, x1, out, error, max_pixel[, threads, src, plan,
 * sample, median, error32]) -> rows done.
 */
static PyObject *py_records(PyObject *self, PyObject *args)
{
    (void)self;
    Py_buffer b[RECORDS_BUFFERS];
    records_args a;
    int threads, median_ok;
    if (!records_arguments(args, b, &a, &threads))
        return NULL;
    Py_BEGIN_ALLOW_THREADS
    parallel_rows(records_range, &a, a.n, threads);
    median_ok = records_median(&a);
    Py_END_ALLOW_THREADS
    release_buffers(b, RECORDS_BUFFERS);
    if (!median_ok)
        return PyErr_NoMemory();
    return PyLong_FromSsize_t(a.first_bad);
}

/*
 * A records() call running on a pool thread (records_start). It holds its buffers, so the
 * arrays stay alive, until wait() (or its deallocation, which waits too). The rows are taken
 * in blocks of JOB_BLOCK from a shared counter, by the pool thread and, once it waits, by the
 * owner too: an owner that comes back before the job is done shares what is left instead of
 * idling. Rows are independent, so the result does not depend on who did which block.
 */
typedef struct {
    PyObject_HEAD
    Py_buffer b[RECORDS_BUFFERS];
    records_args a;
    task t;
    int held, queued;
    Py_ssize_t next; /* first row no thread has taken yet (atomic) */
    Py_ssize_t done; /* rows finished, over every thread (atomic) */
    int median_ok;   /* 0 if the median could not get its memory */
} RecordsJob;

#define JOB_BLOCK (4 * CHUNK)

/* Take blocks of the job's rows until none is left (task function; lo and hi unused). */
static void job_rows(void *ctx, Py_ssize_t lo, Py_ssize_t hi)
{
    (void)lo;
    (void)hi;
    RecordsJob *job = ctx;
    Py_ssize_t n = job->a.n;
    for (;;) {
#if defined(__GNUC__)
        Py_ssize_t start = __atomic_fetch_add(&job->next, JOB_BLOCK, __ATOMIC_RELAXED);
#else /* no pool without pthreads: one thread takes every block */
        Py_ssize_t start = job->next;
        job->next += JOB_BLOCK;
#endif
        if (start >= n)
            return;
        Py_ssize_t end = start + JOB_BLOCK < n ? start + JOB_BLOCK : n;
        records_range(&job->a, start, end);
#if defined(__GNUC__)
        /* A row needs the general path: the caller drops these records. The blocks not taken
         * yet lie after it, so the first such row is already known. */
        if (__atomic_load_n(&job->a.first_bad, __ATOMIC_RELAXED) < n)
            return;
        /* The thread that finishes the last block (all rows done) takes the median, so that
         * the owner does not read the errors another core wrote. */
        if (__atomic_add_fetch(&job->done, end - start, __ATOMIC_ACQ_REL) == n)
            job->median_ok = records_median(&job->a);
#else
        if (job->a.first_bad < n)
            return;
        job->done += end - start;
        if (job->done == n)
            job->median_ok = records_median(&job->a);
#endif
    }
}

static void job_settle(RecordsJob *job)
{
    if (!job->held)
        return;
    if (job->queued) {
        Py_BEGIN_ALLOW_THREADS
        if (job->t.generation != pool_generation) {
            /* Started before a fork: this child has no pool thread, and the block that thread
             * was doing is not done here. Do every row again (same values). */
            if (!job->t.done) {
                job->next = 0;
                job->done = 0;
                job_rows(job, 0, 0);
            }
        } else {
            job_rows(job, 0, 0); /* share the blocks the pool thread has not taken yet */
            pool_wait(&job->t);  /* wait for the one it is doing (or run it: nothing left) */
        }
        Py_END_ALLOW_THREADS
    }
    release_buffers(job->b, RECORDS_BUFFERS);
    job->held = 0;
}

static PyObject *job_wait(PyObject *self, PyObject *unused)
{
    (void)unused;
    RecordsJob *job = (RecordsJob *)self;
    job_settle(job);
    if (!job->median_ok)
        return PyErr_NoMemory();
    return PyLong_FromSsize_t(job->a.first_bad);
}

static void job_dealloc(PyObject *self)
{
    job_settle((RecordsJob *)self);
    Py_TYPE(self)->tp_free(self);
}

static PyMethodDef job_methods[] = {
    {"wait", job_wait, METH_NOARGS,
     "wait() -> int: block until the rows are done (the GIL released), release the buffers and\n"
     "return what records() returns; later calls return it again."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject RecordsJobType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "tri_node.triangulation._kernel.RecordsJob",
    .tp_basicsize = sizeof(RecordsJob),
    .tp_dealloc = job_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "A records() call running on a worker thread; see records_start.",
    .tp_methods = job_methods,
};

/* records_start(<the arguments of records>) -> RecordsJob: the same rows on a pool thread. */
static PyObject *py_records_start(PyObject *self, PyObject *args)
{
    (void)self;
    RecordsJob *job = PyObject_New(RecordsJob, &RecordsJobType);
    if (job == NULL)
        return NULL;
    job->held = job->queued = 0;
    job->median_ok = 1;
    int threads;
    if (!records_arguments(args, job->b, &job->a, &threads)) {
        Py_DECREF(job);
        return NULL;
    }
    job->held = 1;
    job->next = 0;
    job->done = 0;
    job->median_ok = 1;
    job->t.fn = job_rows;
    job->t.ctx = job;
    job->t.spin_ns = JOB_SPIN_NS;
    job->t.lo = 0;
    job->t.hi = job->a.n;
    job->queued = pool_submit(&job->t, 1);
    if (!job->queued) { /* no thread could be started: do it now */
        Py_BEGIN_ALLOW_THREADS
        job_rows(job, 0, 0);
        Py_END_ALLOW_THREADS
    }
    return (PyObject *)job;
}

/* ---- Hartley normalisation (_polynomial._normalising) ------------------------------------ */

/* The median of a, b and c (no NaN). */
static double median3(double a, double b, double c)
{
    double lo = a < b ? a : b, hi = a < b ? b : a;
    return c < lo ? lo : (c > hi ? hi : c);
}

/*
 * Move the values of a[lo..hi] that satisfy `x < p` (strict) or `x <= p` (!strict) to the
 * front of the range; return the index after them. Branch-free (the swap is unconditional), so
 * fresh data cost no mispredicted branches.
 */
static Py_ssize_t partition_front(double *a, Py_ssize_t lo, Py_ssize_t hi, double p, int strict)
{
    Py_ssize_t s = lo;
    if (strict)
        for (Py_ssize_t i = lo; i <= hi; ++i) {
            double x = a[i];
            a[i] = a[s];
            a[s] = x;
            s += x < p;
        }
    else
        for (Py_ssize_t i = lo; i <= hi; ++i) {
            double x = a[i];
            a[i] = a[s];
            a[s] = x;
            s += x <= p;
        }
    return s;
}

/*
 * The k-th smallest of a[0..n) (no NaN; the array is reordered so that a[0..k) <= a[k]).
 * Quickselect with a median-of-three pivot; when the pivot is the range's least value, a
 * three-way split (values below, equal to and above it), so runs of equal values (all-zero
 * errors) take linear time; small ranges are finished by insertion sort.
 */
static double select_kth(double *a, Py_ssize_t n, Py_ssize_t k)
{
    Py_ssize_t lo = 0, hi = n - 1;
    while (hi - lo > 16) {
        double p = median3(a[lo], a[lo + (hi - lo) / 2], a[hi]);
        Py_ssize_t below = partition_front(a, lo, hi, p, 1); /* [lo, below) < p */
        if (k < below) {
            hi = below - 1;
            continue;
        }
        if (below > lo) { /* the range shrinks without setting the values equal to p apart */
            lo = below;
            continue;
        }
        /* p is the range's least value: set its copies apart so that the range shrinks. */
        Py_ssize_t equal = partition_front(a, below, hi, p, 0); /* [below, equal) == p */
        if (k < equal)
            return a[k]; /* == p (a zero keeps the sign it has in a) */
        lo = equal; /* p itself is in [below, equal): the range shrinks */
    }
    for (Py_ssize_t i = lo + 1; i <= hi; ++i) {
        double x = a[i];
        Py_ssize_t j = i;
        for (; j > lo && a[j - 1] > x; --j)
            a[j] = a[j - 1];
        a[j] = x;
    }
    return a[k];
}

/* np.median of n > 0 finite values (reorders a): the middle one, or the mean of the two. */
static double median(double *a, Py_ssize_t n)
{
    double upper = select_kth(a, n, n / 2);
    if (n % 2)
        return upper;
    /* The largest of the lower half is the other middle value. */
    double lower = a[0];
    for (Py_ssize_t i = 1; i < n / 2; ++i)
        lower = a[i] > lower ? a[i] : lower;
    return (lower + upper) / 2.0;
}

/*
 * sample_median(values, max_sample) -> float: np.median of values[::step], step = ceil(n /
 * max_sample) when n > max_sample (else every value), NaN if that sample is empty or holds a
 * NaN: tri_node.pipeline's median of a frame's reprojection errors (non-negative values, so
 * the sign of a zero never matters). values: contiguous float64.
 */
static double sample_median_of(const double *values, Py_ssize_t n, Py_ssize_t max_sample,
                               int *no_memory)
{
    if (n == 0)
        return NAN;
    Py_ssize_t step = n > max_sample ? (n + max_sample - 1) / max_sample : 1;
    Py_ssize_t m = (n + step - 1) / step;
    double *sample = malloc((size_t)m * sizeof(double)); /* no GIL needed (pool threads) */
    if (sample == NULL) {
        *no_memory = 1;
        return NAN;
    }
    int nan = 0;
    for (Py_ssize_t i = 0, j = 0; i < n; i += step, ++j) {
        sample[j] = values[i];
        nan |= values[i] != values[i];
    }
    double answer = nan ? NAN : median(sample, m);
    free(sample);
    return answer;
}

static PyObject *py_sample_median(PyObject *self, PyObject *args)
{
    (void)self;
    Py_buffer v;
    Py_ssize_t max_sample;
    if (!PyArg_ParseTuple(args, "y*n", &v, &max_sample))
        return NULL;
    PyObject *result = NULL;
    if (v.len % 8 != 0 || max_sample < 1) {
        PyErr_SetString(PyExc_ValueError, "sample_median: float64 values and max_sample >= 1");
        goto done;
    }
    int no_memory = 0;
    double answer = sample_median_of(v.buf, v.len / 8, max_sample, &no_memory);
    result = no_memory ? PyErr_NoMemory() : PyFloat_FromDouble(answer);
done:
    PyBuffer_Release(&v);
    return result;
}

/* ---- The median of many float32 arrays (the replay's summary) ----------------------------- */

typedef struct {
    const float *const *data;
    const Py_ssize_t *len;
    float lo, hi;        /* the values in [lo, hi] are collected */
    Py_ssize_t *below;   /* per CHUNK of vectors (a slot): values below lo ... */
    Py_ssize_t *inside;  /* ... and in [lo, hi] */
    uint8_t *flags;      /* per slot: 1 a NaN, 2 its share of out overflowed */
    double *out;         /* slot s collects into out[at[s] .. at[s + 1]) */
    const Py_ssize_t *at;
    int exact;           /* each share has room for all it collects, and its spare place */
} parts_args;

/*
 * Slots lo / CHUNK .. of the vectors [lo, hi): count the values below and in [lo, hi] and
 * collect the latter, in one branch-free pass (a value is stored at the slot's next place
 * whether it is kept or not, so each share keeps one place spare; a share that would
 * overflow stops collecting and only counts).
 */
ROW_LOOPS static void parts_pass(void *ctx, Py_ssize_t lo, Py_ssize_t hi)
{
    parts_args *a = ctx;
    const float low = a->lo, high = a->hi;
    for (Py_ssize_t first = lo; first < hi; first += CHUNK) {
        Py_ssize_t slot = first / CHUNK, last = first + CHUNK < hi ? first + CHUNK : hi;
        double *out = a->out + a->at[slot];
        Py_ssize_t room = a->at[slot + 1] - a->at[slot], k = 0, below = 0, inside = 0;
        int nan = 0, overflow = 0;
        for (Py_ssize_t p = first; p < last; ++p) {
            const float *v = a->data[p];
            Py_ssize_t n = a->len[p];
            if (!a->exact && !overflow && k + n >= room)
                overflow = 1; /* this vector might not fit: count only from here on */
            if (overflow) {
                for (Py_ssize_t i = 0; i < n; ++i) {
                    float x = v[i];
                    nan |= x != x;
                    below += x < low;
                    inside += (x >= low) & (x <= high);
                }
                continue;
            }
            Py_ssize_t start = k;
            for (Py_ssize_t i = 0; i < n; ++i) {
                float x = v[i];
                nan |= x != x;
                below += x < low;
                out[k] = x;
                k += (x >= low) & (x <= high);
            }
            inside += k - start;
        }
        a->below[slot] = below;
        a->inside[slot] = inside;
        a->flags[slot] = (uint8_t)(nan | (overflow << 1));
    }
}

/* Value `index` of the concatenation (index < the total length), via a running cursor. */
typedef struct {
    Py_ssize_t part, start;
} parts_cursor;

static float parts_at(const float *const *data, const Py_ssize_t *len, parts_cursor *c,
                      Py_ssize_t index)
{
    while (index >= c->start + len[c->part]) {
        c->start += len[c->part];
        ++c->part;
    }
    return data[c->part][index - c->start];
}

/*
 * np.median of the concatenation of `count` float32 vectors (NaN if empty or any NaN), the
 * middle one or the mean of the two computed in float32 as numpy does, without the
 * concatenation. An even sample of the values gives two values that bracket the middle ranks
 * with a wide margin (Floyd and Rivest); one pass over the vectors (split between `threads`)
 * counts the values below the bracket and collects those inside, and the middle ranks are
 * selected among the latter. Should the bracket miss them or a share overflow (very rarely),
 * the pass is done again with room for everything it has to collect. Returns -1 (nothing
 * set) if memory runs out.
 */
static int median_of_parts(const float *const *data, const Py_ssize_t *len, Py_ssize_t count,
                           int threads, double *answer)
{
    Py_ssize_t m = 0;
    for (Py_ssize_t p = 0; p < count; ++p)
        m += len[p];
    if (m == 0) {
        *answer = NAN;
        return 0;
    }
    Py_ssize_t rank_lo = (m - 1) / 2, rank_hi = m / 2;
    Py_ssize_t slots = (count + CHUNK - 1) / CHUNK;
    Py_ssize_t step = m > 65536 ? m / 65536 : 1, samples = (m + step - 1) / step;
    Py_ssize_t *counts = calloc((size_t)(3 * slots + 1), sizeof *counts);
    uint8_t *flags = calloc((size_t)slots, 1);
    double *sample = malloc((size_t)(2 * samples) * sizeof *sample);
    double *picked = NULL;
    int status = -1;
    if (counts == NULL || flags == NULL || sample == NULL)
        goto done;
    Py_ssize_t *below_of = counts, *inside_of = counts + slots, *at = counts + 2 * slots;
    parts_cursor cursor = {0, 0};
    int sample_nan = 0;
    for (Py_ssize_t j = 0; j < samples; ++j) {
        sample[j] = parts_at(data, len, &cursor, j * step);
        sample_nan |= sample[j] != sample[j];
    }
    if (sample_nan) {
        *answer = NAN;
        status = 0;
        goto done;
    }
    parts_args a = {data, len, -INFINITY, INFINITY, below_of, inside_of, flags, NULL, at, 0};
    /* The sample's ranks of the middle, widened by about four standard deviations. */
    Py_ssize_t margin = (Py_ssize_t)(4.0 * sqrt((double)samples)) + 8;
    Py_ssize_t centre = (Py_ssize_t)((double)rank_lo / (double)m * (double)samples);
    Py_ssize_t k_lo = centre - margin, k_hi = centre + margin;
    if (k_lo > 0) {
        memcpy(sample + samples, sample, (size_t)samples * sizeof *sample);
        a.lo = (float)select_kth(sample + samples, samples, k_lo);
    }
    if (k_hi < samples - 1) {
        memcpy(sample + samples, sample, (size_t)samples * sizeof *sample);
        a.hi = (float)select_kth(sample + samples, samples, k_hi);
    }
    /* First attempt: room for twice the share of the sample in the bracket, and some. */
    double share = (double)((k_hi < samples ? k_hi : samples) - (k_lo > 0 ? k_lo : 0) + 1) /
                   (double)samples;
    int everything = 0; /* the bracket missed: collect every value */
    for (int attempt = 0; attempt < 3; ++attempt) {
        Py_ssize_t total = 0;
        for (Py_ssize_t s = 0; s < slots; ++s) {
            Py_ssize_t values = 0, hi_part = (s + 1) * CHUNK < count ? (s + 1) * CHUNK : count;
            for (Py_ssize_t p = s * CHUNK; p < hi_part; ++p)
                values += len[p];
            Py_ssize_t room = attempt == 0 ? (Py_ssize_t)(2.0 * share * (double)values) + 4096
                                           : inside_of[s] + 1; /* exact, with the spare */
            if (everything || room > values + 1)
                room = values + 1;
            at[s] = total;
            total += room;
        }
        at[slots] = total;
        a.exact = attempt > 0;
        free(picked);
        picked = malloc((size_t)(total + 1) * sizeof *picked);
        if (picked == NULL)
            goto done;
        a.out = picked;
        parallel_rows(parts_pass, &a, count, threads);
        Py_ssize_t below = 0, inside = 0;
        int overflow = 0;
        for (Py_ssize_t s = 0; s < slots; ++s) {
            if (flags[s] & 1) {
                *answer = NAN;
                status = 0;
                goto done;
            }
            overflow |= flags[s] & 2;
            below += below_of[s];
            inside += inside_of[s];
        }
        if (below > rank_lo || below + inside <= rank_hi) { /* the bracket missed: take all */
            a.lo = -INFINITY;
            a.hi = INFINITY;
            everything = 1;
            continue;
        }
        if (overflow)
            continue; /* again, with room for exactly what each slot has to collect */
        /* Close the gaps between the shares, then select the middle ranks. */
        Py_ssize_t packed = 0;
        for (Py_ssize_t s = 0; s < slots; ++s) {
            if (inside_of[s] > 0)
                memmove(picked + packed, picked + at[s], (size_t)inside_of[s] * sizeof *picked);
            packed += inside_of[s];
        }
        /* select_kth leaves the values before the k-th no larger than it: the largest of
         * them is the other middle value. */
        Py_ssize_t k = rank_hi - below;
        float upper = (float)select_kth(picked, inside, k);
        float result = upper;
        if (rank_lo != rank_hi) {
            double lower = picked[0];
            for (Py_ssize_t i = 1; i < k; ++i)
                lower = picked[i] > lower ? picked[i] : lower;
            result = ((float)lower + upper) / 2.0f;
        }
        *answer = result;
        status = 0;
        break;
    }
done:
    free(counts);
    free(flags);
    free(sample);
    free(picked);
    return status;
}

static PyObject *py_median_of_parts(PyObject *self, PyObject *args)
{
    (void)self;
    PyObject *seq;
    int threads = 1;
    if (!PyArg_ParseTuple(args, "O|i", &seq, &threads))
        return NULL;
    PyObject *fast = PySequence_Fast(seq, "median_of_parts: a sequence of float32 vectors");
    if (fast == NULL)
        return NULL;
    Py_ssize_t count = PySequence_Fast_GET_SIZE(fast);
    Py_buffer *bufs = PyMem_Calloc((size_t)(count > 0 ? count : 1), sizeof *bufs);
    const float **data = PyMem_Malloc((size_t)(count > 0 ? count : 1) * sizeof *data);
    Py_ssize_t *len = PyMem_Malloc((size_t)(count > 0 ? count : 1) * sizeof *len);
    PyObject *result = NULL;
    Py_ssize_t got = 0;
    if (bufs == NULL || data == NULL || len == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    for (; got < count; ++got) {
        PyObject *item = PySequence_Fast_GET_ITEM(fast, got);
        if (PyObject_GetBuffer(item, &bufs[got], PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0)
            goto done;
        if (bufs[got].itemsize != 4 || bufs[got].ndim != 1 || !native_float(&bufs[got])) {
            PyBuffer_Release(&bufs[got]);
            PyErr_SetString(PyExc_ValueError,
                            "median_of_parts: every part must be a 1-D C-contiguous native "
                            "float32 array");
            goto done;
        }
        data[got] = bufs[got].buf;
        len[got] = bufs[got].shape[0];
    }
    double answer = NAN;
    int status;
    Py_BEGIN_ALLOW_THREADS
    status = median_of_parts(data, len, count, threads, &answer);
    Py_END_ALLOW_THREADS
    result = status < 0 ? PyErr_NoMemory() : PyFloat_FromDouble(answer);
done:
    for (Py_ssize_t i = 0; i < got; ++i)
        PyBuffer_Release(&bufs[i]);
    PyMem_Free(bufs);
    PyMem_Free(data);
    PyMem_Free(len);
    Py_DECREF(fast);
    return result;
}

/* Check that a buffer is a 1-D float64 or float32 vector (any stride, aligned or not). */
static int is_float_vector(const Py_buffer *b)
{
    return b->ndim == 1 && native_float(b);
}

/* Element i of such a vector, as a double (a float32 widens exactly). */
static double vector_at(const Py_buffer *b, Py_ssize_t i)
{
    const char *p = (const char *)b->buf + i * b->strides[0];
    if (b->itemsize == 4) {
        float f;
        memcpy(&f, p, sizeof f);
        return f;
    }
    double d;
    memcpy(&d, p, sizeof d);
    return d;
}

/*
 * _polynomial._normalising of the vectors u, v (n values each, any stride): (k, cu, cv) into
 * out. Returns -1 (with MemoryError set, the GIL held) if the sample cannot be allocated.
 */
static int normalise(const Py_buffer *ub, const Py_buffer *vb, Py_ssize_t sample, double out[3])
{
    Py_ssize_t n = ub->shape[0];
    Py_ssize_t step = n > sample ? (n + sample - 1) / sample : 1;
    Py_ssize_t m = (n + step - 1) / step;
    double *buf = PyMem_Malloc((size_t)(3 * (m > 0 ? m : 1)) * sizeof(double));
    if (!buf) {
        PyErr_NoMemory();
        return -1;
    }
    double k = 1.0, cu = 0.0, cv = 0.0;
    double *us = buf, *vs = buf + m, *ds = buf + 2 * m;
    Py_ssize_t count = 0;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < n; i += step) {
        double u = vector_at(ub, i), v = vector_at(vb, i);
        if (isfinite(u) && isfinite(v)) {
            us[count] = u;
            vs[count] = v;
            ++count;
        }
    }
    if (count > 0) {
        /* Select in a copy: us and vs stay paired for the spread. */
        double mu, mv;
        memcpy(ds, us, (size_t)count * sizeof(double));
        mu = median(ds, count);
        memcpy(ds, vs, (size_t)count * sizeof(double));
        mv = median(ds, count);
        if (isfinite(mu) && isfinite(mv)) {
            for (Py_ssize_t i = 0; i < count; ++i) {
                double du = us[i] - mu, dv = vs[i] - mv;
                ds[i] = sqrt(du * du + dv * dv);
            }
            double spread = median(ds, count);
            if (isfinite(spread)) {
                k = 1.0 / (spread > 1.0 ? spread : 1.0);
                cu = mu;
                cv = mv;
            }
        }
    }
    Py_END_ALLOW_THREADS
    PyMem_Free(buf);
    out[0] = k;
    out[1] = cu;
    out[2] = cv;
    return 0;
}

/*
 * _polynomial._quantised: k to the power of two at or below it, the centre to a multiple of
 * 0.125 / k (rint rounds half to even, as Python's round does); unchanged if that grid
 * overflows. The same bits as the Python code, signs of zero included.
 */
static void quantise(double frame[3])
{
    int exponent;
    (void)frexp(frame[0], &exponent);
    double kq = ldexp(1.0, exponent - 1);
    double grid = 0.125 / kq;
    if (!isfinite(grid))
        return;
    frame[0] = kq;
    /* + 0.0: Python's round gives the integer 0, never -0, for -0.5 <= x <= 0. */
    frame[1] = (rint(frame[1] / grid) + 0.0) * grid;
    frame[2] = (rint(frame[2] / grid) + 0.0) * grid;
}

static PyObject *py_normalising(PyObject *self, PyObject *args)
{
    (void)self;
    PyObject *uo, *vo;
    Py_ssize_t sample;
    if (!PyArg_ParseTuple(args, "OOn", &uo, &vo, &sample))
        return NULL;
    Py_buffer ub, vb;
    if (PyObject_GetBuffer(uo, &ub, PyBUF_STRIDED_RO | PyBUF_FORMAT) < 0)
        return NULL;
    if (PyObject_GetBuffer(vo, &vb, PyBUF_STRIDED_RO | PyBUF_FORMAT) < 0) {
        PyBuffer_Release(&ub);
        return NULL;
    }
    PyObject *result = NULL;
    double frame[3];
    if (!is_float_vector(&ub) || !is_float_vector(&vb) || ub.shape[0] != vb.shape[0] ||
        sample < 1)
        PyErr_SetString(PyExc_ValueError, "u, v: two float64 or float32 vectors of one length");
    else if (normalise(&ub, &vb, sample, frame) == 0)
        result = Py_BuildValue("(ddd)", frame[0], frame[1], frame[2]);
    PyBuffer_Release(&ub);
    PyBuffer_Release(&vb);
    return result;
}

static PyObject *py_frames(PyObject *self, PyObject *args)
{
    (void)self;
    PyObject *objects[4];
    Py_ssize_t sample;
    if (!PyArg_ParseTuple(args, "OOOOn", &objects[0], &objects[1], &objects[2], &objects[3],
                          &sample))
        return NULL;
    Py_buffer bufs[4];
    int got = 0;
    PyObject *result = NULL;
    for (; got < 4; ++got)
        if (PyObject_GetBuffer(objects[got], &bufs[got], PyBUF_STRIDED_RO | PyBUF_FORMAT) < 0)
            goto done;
    int shapes_ok = sample >= 1;
    for (int i = 0; i < 4; ++i)
        shapes_ok &= is_float_vector(&bufs[i]) && bufs[i].shape[0] == bufs[0].shape[0];
    if (!shapes_ok) {
        PyErr_SetString(PyExc_ValueError,
                        "u0, v0, u1, v1: four float64 or float32 vectors of one length");
        goto done;
    }
    double f0[3], f1[3];
    if (normalise(&bufs[0], &bufs[1], sample, f0) < 0 ||
        normalise(&bufs[2], &bufs[3], sample, f1) < 0)
        goto done;
    quantise(f0);
    quantise(f1);
    result = Py_BuildValue("((ddd)(ddd))", f0[0], f0[1], f0[2], f1[0], f1[1], f1[2]);
done:
    for (int i = 0; i < got; ++i)
        PyBuffer_Release(&bufs[i]);
    return result;
}

/* ---- Python glue ------------------------------------------------------------------------ */

static int check_len(const Py_buffer *buf, Py_ssize_t items, Py_ssize_t itemsize,
                     const char *name)
{
    if (buf->len != items * itemsize) {
        PyErr_Format(PyExc_ValueError, "%s: expected %zd bytes, got %zd", name,
                     items * itemsize, buf->len);
        return 0;
    }
    return 1;
}

static void release_all(Py_buffer **buffers, size_t count)
{
    for (size_t i = 0; i < count; ++i)
        PyBuffer_Release(buffers[i]);
}

static PyObject *py_polynomial(PyObject *self, PyObject *args)
{
    (void)self;
    Py_buffer F, e0, e1, P0, P1, x0, x1, X, status;
    int threads = 1;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*y*w*w*|i", &F, &e0, &e1, &P0, &P1, &x0, &x1, &X,
                          &status, &threads))
        return NULL;
    Py_buffer *all[] = {&F, &e0, &e1, &P0, &P1, &x0, &x1, &X, &status};
    PyObject *result = NULL;
    Py_ssize_t n = status.len;
    if (check_len(&F, 9, 8, "F") && check_len(&e0, 3, 8, "e0") && check_len(&e1, 3, 8, "e1") &&
        check_len(&P0, 12, 8, "P0") && check_len(&P1, 12, 8, "P1") &&
        check_len(&x0, 2 * n, 8, "x0") && check_len(&x1, 2 * n, 8, "x1") &&
        check_len(&X, 4 * n, 8, "X")) {
        polynomial_args a = {F.buf, e0.buf, e1.buf, P0.buf, P1.buf, x0.buf, x1.buf, X.buf,
                             status.buf};
        Py_BEGIN_ALLOW_THREADS
        parallel_rows(polynomial_range, &a, n, threads);
        Py_END_ALLOW_THREADS
        result = Py_None;
        Py_INCREF(result);
    }
    release_all(all, sizeof all / sizeof all[0]);
    return result;
}

static PyObject *py_finish(PyObject *self, PyObject *args)
{
    (void)self;
    Py_buffer P0, P1, facts, x0, x1, X, ok, unit, valid, points, error, in_front;
    int threads = 1;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*y*w*w*w*w*w*|i", &P0, &P1, &facts, &x0, &x1, &X,
                          &ok, &unit, &valid, &points, &error, &in_front, &threads))
        return NULL;
    Py_buffer *all[] = {&P0, &P1, &facts, &x0, &x1, &X, &ok, &unit, &valid, &points, &error,
                        &in_front};
    PyObject *result = NULL;
    Py_ssize_t n = ok.len;
    if (check_len(&P0, 12, 8, "P0") && check_len(&P1, 12, 8, "P1") &&
        check_len(&facts, 4, 8, "facts") && check_len(&x0, 2 * n, 8, "x0") &&
        check_len(&x1, 2 * n, 8, "x1") && check_len(&X, 4 * n, 8, "X") &&
        check_len(&unit, 4 * n, 8, "unit") && check_len(&valid, n, 1, "valid") &&
        check_len(&points, 3 * n, 8, "points") && check_len(&error, n, 8, "error") &&
        check_len(&in_front, n, 1, "in_front")) {
        finish_args a = {P0.buf, P1.buf, facts.buf, x0.buf, x1.buf, X.buf, ok.buf,
                         unit.buf, points.buf, error.buf, valid.buf, in_front.buf};
        Py_BEGIN_ALLOW_THREADS
        parallel_rows(finish_range, &a, n, threads);
        Py_END_ALLOW_THREADS
        result = Py_None;
        Py_INCREF(result);
    }
    release_all(all, sizeof all / sizeof all[0]);
    return result;
}

static PyMethodDef methods[] = {
    {"polynomial", py_polynomial, METH_VARARGS,
     "polynomial(F, e0, e1, P0, P1, x0, x1, X, status[, threads]): certified fast path of the\n"
     "Polynomial method and the ray intersection, row by row. Status per row: 0 done (X written),\n"
     "1 unusable (X NaN), 2 to be solved by the numpy root set."},
    {"finish", py_finish, METH_VARARGS,
     "finish(P0, P1, facts, x0, x1, X, ok, unit, valid, points, error, in_front[, threads]):\n"
     "derived fields of a two-view result; facts = (sign det M0, sign det M1, |P0 row 3|, |P1 row 3|)."},
    {"normalising", py_normalising, METH_VARARGS,
     "normalising(u, v, sample) -> (k, cu, cv): _polynomial._normalising of two float64\n"
     "vectors (any stride)."},
    {"records", py_records, METH_VARARGS,
     "records(F, e0, e1, P0, P1, facts, x0, x1, out, error, max_pixel[, threads, src, plan,\n"
     "sample, median, error32]) -> int: polynomial and finish in one pass, x, y, z,\n"
     "reprojection_error\n"
     "written as float32 at offsets 0-12 of each record of out; returns n, or the first row\n"
     "that needs the general path. threads (default 1) splits the rows over the worker pool;\n"
     "src ((N, S) uint8 input records) and plan ((K, 3) int64: source offset, output offset,\n"
     "size) copy carried fields into each record; with sample > 0, median (one float64) gets\n"
     "sample_median(error, sample) once every row is done; error32 (N float32) gets the\n"
     "errors as float32 too (the records' values, packed)."},
    {"records_start", py_records_start, METH_VARARGS,
     "records_start(<the arguments of records>) -> RecordsJob: the same work on a worker\n"
     "thread (threads is ignored); its wait() returns what records() would, median written."},
    {"sample_median", py_sample_median, METH_VARARGS,
     "sample_median(values, max_sample) -> float: np.median of an even sample of at most\n"
     "max_sample of the float64 values (NaN if empty or any NaN in the sample)."},
    {"median_of_parts", py_median_of_parts, METH_VARARGS,
     "median_of_parts(parts[, threads]) -> float: np.median of the concatenation of 1-D\n"
     "float32 arrays (NaN if empty or any NaN), without concatenating them."},
    {"frames", py_frames, METH_VARARGS,
     "frames(u0, v0, u1, v1, sample) -> ((k, cu, cv), (k, cu, cv)): the quantised normalising\n"
     "frames of both images, _polynomial._quantised(*_normalising(u, v)) for each."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_kernel", "Compiled per-row kernels of the two-view core.", -1,
    methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__kernel(void)
{
    if (PyType_Ready(&RecordsJobType) < 0)
        return NULL;
    if (!pool_init()) {
        PyErr_SetString(PyExc_RuntimeError, "_kernel: cannot register the fork handler");
        return NULL;
    }
    PyObject *m = PyModule_Create(&module);
    if (m != NULL && PyModule_AddObjectRef(m, "RecordsJob", (PyObject *)&RecordsJobType) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
