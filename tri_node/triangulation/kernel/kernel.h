/*
 * Compiled per-row kernels of the core (module tri_node.triangulation._kernel): what
 * the files of this folder share.
 *
 * The numpy code in _polynomial.py, _lindstrom.py, _core.py and _result.py is the reference:
 * every function here performs, row by row, the same IEEE operations in the same order as the
 * numpy expressions it replaces (no fused multiply-add: the module is built with
 * -ffp-contract=off), so a row it finishes is bit-identical to the numpy answer. Rows it
 * cannot finish on the certified fast path are flagged and the caller gives them to numpy.
 *
 * Arguments are contiguous float64 (or uint8) buffers; the Python wrapper (_accel.py) checks
 * their shapes, these files check their byte lengths. The GIL is released while rows run.
 *
 *   polynomial.c  the Polynomial method's certified fast path and the ray intersection
 *   lindstrom.c   Lindstrom's two iterations (the same intersection)
 *   finish.c      the derived fields of a two-view result
 *   records.c     both in one pass, written into output records
 *   job.c         that pass on a worker thread (records_start, RecordsJob)
 *   pool.c        the worker threads that calls split their rows over
 *   select.c      selection: medians, the sample median, Hartley normalisation (and of
 *                 every image of an N-view rig, image_frames())
 *   multiview.c   N-view triangulation: the DLT and the optimal method (views()), its DLT in
 *                 views_dlt.c, the derived fields of its result in views_finish.c
 *                 (views_finish()), its Levenberg-Marquardt from given starts in
 *                 views_refine.c (refine())
 *   module.c      buffer checks, the method table and the module's initialisation
 */
#ifndef TRI_NODE_KERNEL_H
#define TRI_NODE_KERNEL_H

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <float.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#if !defined(_WIN32)
#include <pthread.h>
#include <time.h>
#endif

/* What is declared below is internal to the extension: only PyInit__kernel is exported. */
#if defined(__GNUC__)
#pragma GCC visibility push(hidden)
#endif

/* Row status written by polynomial(). */
enum { ROW_DONE = 0, ROW_UNUSABLE = 1, ROW_FALLBACK = 2 };

#define EPS DBL_EPSILON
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

/* ---- Row maths of the derived fields (finish.c and records.c) --------------------------- */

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
 * facts (CameraFacts.packed of two cameras): sign of det M of each camera, |P row 3| of each,
 * then the constants of the validity tests (_validity.kernel_facts): the squared depth floors
 * and rounding floors of each camera, the baseline's line matrix (4x4, row-major) and its
 * squared tolerance.
 */
enum { FACT_DEPTH = 4, FACT_ROUND = 6, FACT_LINE = 8, FACT_TOL = 24, FACTS = 25 };

/*
 * One row of the second stage (Triangulation.reprojection_error, in_front) for the unit row
 * X0..X3 and the pixels p0, p1: the reprojection error into *e and the depths p3 . X of both
 * cameras into *d0, *d1; returns whether the point is in front of both cameras (facts as for
 * finish()).
 */
ALWAYS_INLINE int64_t reproject_row(const double *P0, const double *P1, const double *facts,
                                    double X0, double X1, double X2, double X3, double pu0,
                                    double pv0, double pu1, double pv1, double *e, double *d0,
                                    double *d1)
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
    *d0 = a2;
    *d1 = b2;
    return ((facts[0] * a2) * X3 > 1e-12 * facts[2]) & ((facts[1] * b2) * X3 > 1e-12 * facts[3]);
}

/*
 * The validity tests of _validity._exact for the unit row X0..X3 with depths d0, d1: whether
 * the point lies off the line through the two centres (gg > tol2 (gg + hh)) and off both
 * principal planes (d^2 > floor2 |T X|^2 + round2, |T X|^2 = gg + hh).
 */
ALWAYS_INLINE int64_t valid_row(const double *facts, double X0, double X1, double X2, double X3,
                                double d0, double d1)
{
    const double *W = facts + FACT_LINE;
    double g0 = ((W[0] * X0 + W[1] * X1) + W[2] * X2) + W[3] * X3;
    double g1 = ((W[4] * X0 + W[5] * X1) + W[6] * X2) + W[7] * X3;
    double a0 = ((W[8] * X0 + W[9] * X1) + W[10] * X2) + W[11] * X3;
    double a1 = ((W[12] * X0 + W[13] * X1) + W[14] * X2) + W[15] * X3;
    double gg = g0 * g0 + g1 * g1;
    double hh = a0 * a0 + a1 * a1;
    double tt = gg + hh;
    int64_t line = gg > facts[FACT_TOL] * tt;
    int64_t off0 = d0 * d0 > facts[FACT_DEPTH] * tt + facts[FACT_ROUND];
    int64_t off1 = d1 * d1 > facts[FACT_DEPTH + 1] * tt + facts[FACT_ROUND + 1];
    return line & off0 & off1;
}

/* ---- polynomial.c ----------------------------------------------------------------------- */

/*
 * The ray intersection of corrected pixels (_core.intersect_corrected) for the n rows of a
 * chunk, pixels and points by columns: row i's point into X[i], X[CHUNK + i], X[2 * CHUNK + i],
 * X[3 * CHUNK + i]; done[i] is cleared where the construction fixes no point (x0 on its
 * epipole), which the caller leaves to numpy (polynomial.c and lindstrom.c).
 */
ALWAYS_INLINE void intersect_rows(const double *restrict F, const double *restrict P0,
                                  const double *restrict P1, const double *restrict cu0,
                                  const double *restrict cv0, const double *restrict cu1,
                                  const double *restrict cv1, int n, double *restrict X,
                                  int64_t *restrict done)
{
    for (int i = 0; i < n; ++i) {
        double u0 = cu0[i], v0 = cv0[i], u1 = cu1[i], v1 = cv1[i];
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
        done[i] = done[i] & nondegenerate;
    }
}

/*
 * The certified fast path and the ray intersection for the n <= CHUNK rows of a chunk, pixels
 * and points by columns (ROW_LOOPS: one variant per x86-64 level).
 */
void polynomial_chunk(const double *restrict F, const double *restrict e0,
                      const double *restrict e1, const double *restrict P0,
                      const double *restrict P1, const double *restrict cu0,
                      const double *restrict cv0, const double *restrict cu1,
                      const double *restrict cv1, int n, double *restrict X,
                      uint8_t *restrict status);

PyObject *py_polynomial(PyObject *self, PyObject *args);

/* The rows of a two-view call (polynomial(), lindstrom()): pixels (N, 2), points (N, 4). */
typedef struct {
    const double *F, *e0, *e1, *P0, *P1, *x0, *x1; /* e0, e1: the Polynomial method's only */
    double *X;
    uint8_t *status;
    int lindstrom; /* lindstrom_chunk instead of polynomial_chunk */
} pair_args;

/* Run them CHUNK at a time over up to `threads` threads (call without the GIL). */
void pair_rows(pair_args *a, Py_ssize_t n, int threads);

/* ---- lindstrom.c ------------------------------------------------------------------------ */

/*
 * Lindstrom's two iterations, their stationarity test and the ray intersection for the n <=
 * CHUNK rows of a chunk (ROW_LOOPS); status ROW_DONE or ROW_FALLBACK.
 */
void lindstrom_chunk(const double *restrict F, const double *restrict P0,
                     const double *restrict P1, const double *restrict cu0,
                     const double *restrict cv0, const double *restrict cu1,
                     const double *restrict cv1, int n, double *restrict X,
                     uint8_t *restrict status);

PyObject *py_lindstrom(PyObject *self, PyObject *args);

/* ---- finish.c --------------------------------------------------------------------------- */

PyObject *py_finish(PyObject *self, PyObject *args);

/* ---- pool.c: splitting rows over threads ------------------------------------------------ */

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

/* Incremented in a forked child, whose pool starts empty. */
extern unsigned pool_generation;

/* Register the fork handler; 0 on failure. */
int pool_init(void);
/* Queue t for one of `workers` threads (started if fewer run); 0 if none could be started. */
int pool_submit(task *t, int workers);
/* Wait until t has run; run it here if no worker has started it (or a fork lost it). */
void pool_wait(task *t);
/* fn over [0, n) split into `threads` ranges of whole chunks (see pool.c). */
void parallel_rows(range_fn fn, void *ctx, Py_ssize_t n, int threads);
/*
 * fn over [0, n) in blocks of BLOCK_ROWS rows, each taken by whichever of `threads` threads
 * (the caller and up to threads - 1 workers) is free first (see pool.c): for calls short
 * enough that a worker's wake-up is a large part of them.
 */
#define BLOCK_ROWS (2 * CHUNK)
void parallel_blocks(range_fn fn, void *ctx, Py_ssize_t n, int threads);

/* ---- records.c: the records pass -------------------------------------------------------- */

/* Pixel rows of records(): (u, v) pairs of float64 or float32, `stride` bytes apart. */
typedef struct {
    const char *p;
    Py_ssize_t stride;
    int single; /* float32 */
} pixel_rows;

/* Bytes of the input records copied into each output record: the carried fields. */
typedef struct {
    const char *src;     /* the first input record */
    Py_ssize_t stride;   /* bytes from one input record to the next */
    const int64_t *plan; /* (source offset, output offset, size) per field */
    int fields;          /* number of triples in plan; 0: nothing to carry */
} carry_plan;

/* The parsed arguments of records() and records_start(). */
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

/* Buffers of records() and records_start(): ten, then src, plan, median and error32 (optional). */
#define RECORDS_BUFFERS 14

/* Release the buffers taken (one never taken has obj NULL). */
void release_buffers(Py_buffer *b, int count);
/* Parse the arguments of records(): 1 with the buffers held, 0 with none held. */
int records_arguments(PyObject *args, Py_buffer b[RECORDS_BUFFERS], records_args *a,
                      int *threads);
/* The rows [lo, hi) of a records() call (a range_fn); lowers a->first_bad if one fails. */
void records_range(void *ctx, Py_ssize_t lo, Py_ssize_t hi);
/* Once every row is done: the median of the errors, if asked for (0 if out of memory). */
int records_median(records_args *a);

PyObject *py_records(PyObject *self, PyObject *args);

/* ---- job.c ------------------------------------------------------------------------------ */

extern PyTypeObject RecordsJobType;

PyObject *py_records_start(PyObject *self, PyObject *args);

/* ---- select.c --------------------------------------------------------------------------- */

/*
 * np.median of values[::step] (step = ceil(n / max_sample) when n > max_sample), NaN if empty
 * or any NaN in the sample; sets *no_memory if the sample cannot be allocated. No GIL needed.
 */
double sample_median_of(const double *values, Py_ssize_t n, Py_ssize_t max_sample,
                        int *no_memory);

PyObject *py_sample_median(PyObject *self, PyObject *args);
PyObject *py_normalising(PyObject *self, PyObject *args);
PyObject *py_frames(PyObject *self, PyObject *args);
PyObject *py_image_frames(PyObject *self, PyObject *args);

/* ---- multiview.c ------------------------------------------------------------------------ */

/* Index of the pair (i, j), i < j, of V views in the order (0, 1), (0, 2), ..., (V-2, V-1). */
static inline int pair_index(int V, int i, int j)
{
    return i * V - i * (i + 1) / 2 + (j - i - 1);
}

/* The views (i, j) of pair k of V views (pair_index's inverse). */
static inline void pair_views(Py_ssize_t V, Py_ssize_t k, Py_ssize_t *i, Py_ssize_t *j)
{
    Py_ssize_t first = 0;
    while (k >= V - 1 - first)
        k -= V - 1 - first++;
    *i = first;
    *j = first + 1 + k;
}

/* Most views views() takes, as many cameras as the pipeline takes (the caller's numpy solves
 * rigs of more). Its buffers are sized by each call's V, not by VIEWS_MAX. */
#define VIEWS_MAX 255

/*
 * Row status written by views(): done (converged), done but Levenberg-Marquardt stopped before
 * converging, unusable (fewer than two plausible observations: X NaN), and to be solved by the
 * caller's numpy (a DLT without certificate, a pair the Polynomial fast path did not finish).
 */
enum { VIEW_DONE = 0, VIEW_NOT_CONVERGED = 1, VIEW_UNUSABLE = 2, VIEW_FALLBACK = 3 };

PyObject *py_views(PyObject *self, PyObject *args);
PyObject *py_refine(PyObject *self, PyObject *args);

/*
 * A chunk's rows by columns (SIMD lanes): the pixels of each of the rig's V views (0 where not
 * observed) and whether it observed the row, u[w][i] for view w and row i. Stages are loops
 * over the rows with the views outside, so that the compiler runs rows side by side. The
 * columns lie in a block of pixels_bytes(V) bytes that pixels_place() lays them over.
 */
typedef struct {
    double (*u)[CHUNK], (*v)[CHUNK];
    int64_t (*seen)[CHUNK];
} chunk_pixels;

/* Bytes of the columns of V views' pixels. */
static inline size_t pixels_bytes(int V)
{
    return (size_t)V * (2 * sizeof(double[CHUNK]) + sizeof(int64_t[CHUNK]));
}

/* Lay px's columns of V views over the pixels_bytes(V) bytes at block (aligned for doubles);
 * returns the byte after them. */
static inline char *pixels_place(chunk_pixels *px, int V, char *block)
{
    px->u = (double (*)[CHUNK])block;
    size_t size = (size_t)V * sizeof(double[CHUNK]);
    px->v = (double (*)[CHUNK])(block + size);
    px->seen = (int64_t (*)[CHUNK])(block + 2 * size);
    return block + pixels_bytes(V);
}

/* Copy row `from` of the pixels a (V views) to row `to` of b. */
static inline void copy_pixel_row(chunk_pixels *b, int to, const chunk_pixels *a, int from, int V)
{
    for (int w = 0; w < V; ++w) {
        b->u[w][to] = a->u[w][from];
        b->v[w][to] = a->v[w][from];
        b->seen[w][to] = a->seen[w][from];
    }
}

/* The rows of a chunk's DLT still uncertified after its first Newton step, packed. */
typedef struct {
    chunk_pixels px;
    double S[10][CHUNK], alpha[CHUNK], X[4][CHUNK];
    int64_t certified[CHUNK];
    int row[CHUNK];
} dlt_rows;

/*
 * The DLT of the first m rows of px (views_dlt.c): the unit null vector with X[3] >= 0 into
 * X (NaN for rows without `enough` observations) and whether its certificate holds into
 * certified (ROW_LOOPS); left is scratch space, its pixels placed for V views.
 */
void dlt_chunk(const double *P, int V, const chunk_pixels *px, int m,
               const int64_t *restrict enough, double (*X)[CHUNK], int64_t *restrict certified,
               dlt_rows *left);

/* Levenberg-Marquardt's rows still iterating, packed at the front (see lm_chunk). */
typedef struct {
    double X[4][CHUNK], cost[CHUNK], mu[CHUNK], polished[CHUNK];
    int row[CHUNK];
    chunk_pixels px;
} lm_rows;

/* The state of one chunk between its stages. */
typedef struct {
    chunk_pixels px;
    double dlt[4][CHUNK], poly[4][CHUNK], c_dlt[CHUNK], c_poly[CHUNK], c_end[CHUNK], X[4 * CHUNK];
    double (*dir)[3][CHUNK]; /* (V, 3, CHUNK): the rows' directions from each centre */
    int16_t (*partner)[CHUNK]; /* (V, CHUNK): each view's widest partner (multi_start) */
    int64_t enough[CHUNK], certified[CHUNK], pair[CHUNK], conv[CHUNK], from_poly[CHUNK];
    /* Each row's start, and a further start's end point, convergence and cost (multi_start). */
    double start[4][CHUNK], try_X[4 * CHUNK], try_cost[CHUNK];
    int64_t try_conv[CHUNK];
    lm_rows lm;
    dlt_rows dlt_left; /* dlt_chunk's scratch */
} chunk_state;

/* Bytes of a chunk state's columns for V views: the pixels of px, lm.px and dlt_left.px, dir
 * and partner (a multiple of 64). */
static inline size_t state_bytes(int V)
{
    return 3 * pixels_bytes(V) + (size_t)V * (sizeof(double[3][CHUNK]) + sizeof(int16_t[CHUNK]));
}

/* n rounded up to a multiple of 64 bytes: the columns start on a cache line. */
static inline size_t line_round(size_t n)
{
    return (n + 63) & ~(size_t)63;
}

/* Lay the columns of s for V views over the state_bytes(V) bytes at block (64-byte aligned). */
static inline void state_place(chunk_state *s, int V, char *block)
{
    block = pixels_place(&s->px, V, block);
    block = pixels_place(&s->lm.px, V, block);
    block = pixels_place(&s->dlt_left.px, V, block);
    s->dir = (double (*)[3][CHUNK])block;
    s->partner = (int16_t (*)[CHUNK])(block + (size_t)V * sizeof(double[3][CHUNK]));
}

/*
 * The pixels of rows [first, first + m) of xs (V, n, 2) into px by columns (0 where not
 * observed: a non-finite coordinate), with each row's number of observing views (count) and
 * whether one of them has a coordinate beyond max_pixel (corrupt).
 */
ALWAYS_INLINE void load_pixels(const double *xs, Py_ssize_t n, int V, Py_ssize_t first, int m,
                               double max_pixel, chunk_pixels *px, int64_t *restrict count,
                               int64_t *restrict corrupt)
{
    for (int i = 0; i < m; ++i)
        count[i] = corrupt[i] = 0;
    for (int w = 0; w < V; ++w) {
        const double *x = xs + 2 * ((Py_ssize_t)w * n + first);
        /* restrict: a view's columns overlap neither each other nor xs (the loop vectorises) */
        double *restrict u_w = px->u[w], *restrict v_w = px->v[w];
        int64_t *restrict seen_w = px->seen[w];
        for (Py_ssize_t i = 0; i < m; ++i) { /* 2 i cannot wrap: a plain stride, no gather */
            double u = x[2 * i], v = x[2 * i + 1];
            int64_t seen = FINITE(u) & FINITE(v);
            u_w[i] = seen ? u : 0.0;
            v_w[i] = seen ? v : 0.0;
            seen_w[i] = seen;
            count[i] += seen;
            corrupt[i] |= seen & ((fabs(u) > max_pixel) | (fabs(v) > max_pixel));
        }
    }
}

/*
 * Levenberg-Marquardt for the rows rows[0..k) of the chunk s from their starts (multiview.c;
 * columns of start, by chunk row, any scale): each row's unit end point into X_end (4 a row,
 * by chunk row), whether it converged into conv and its cost into cost (ROW_LOOPS).
 */
void refine_rows(const double *P, int V, chunk_state *s, const int *rows, int k,
                 const double (*start)[CHUNK], double *X_end, int64_t *conv, double *cost);

/*
 * The facts views_finish() reads (_result.CameraFacts.view_facts), float64: a head of
 * VFACT_HEAD values (V, the number K of pairs with distinct centres, how many rows of the
 * frame are "off" rows (2 or 3), whether the centre tests apply (V > 2) and their squared
 * tolerance), then per camera sign det M, |P row 3|, the squared depth and rounding floors
 * (4 V), the frame (16), per pair i, j, its squared tolerance and line matrix (19 K) and, with
 * the centre tests, each camera's centre matrix (16 V). Matrices are row-major.
 */
enum { VFACT_V = 0, VFACT_PAIRS = 1, VFACT_OFF = 2, VFACT_CENTRES = 3, VFACT_CENTRE_TOL = 4,
       VFACT_HEAD = 5 };

/* The facts of views_finish (_result.CameraFacts.view_facts), parsed. */
typedef struct {
    int V, K, off, centres;
    double centre_tol2;
    const double *det, *row3, *floor2, *round2, *frame, *pairs, *cmat;
} view_facts;

typedef struct {
    const double *P, *xs, *X;
    const uint8_t *status;
    Py_ssize_t n;
    view_facts f;
    double *unit, *points, *error;
    uint8_t *valid, *in_front;
} vfinish_args;


/* The rows [lo, hi) of a views_finish() call (a range_fn). */
void vfinish_range(void *ctx, Py_ssize_t lo, Py_ssize_t hi);

PyObject *py_views_finish(PyObject *self, PyObject *args);

/* ---- module.c: buffer checks ------------------------------------------------------------ */

/* Whether a buffer holds native float64 or float32 values. */
int native_float(const Py_buffer *b);
/* Whether buf holds items * itemsize bytes; else ValueError naming it, and 0. */
int check_len(const Py_buffer *buf, Py_ssize_t items, Py_ssize_t itemsize, const char *name);
/* Release each of count buffers. */
void release_all(Py_buffer **buffers, size_t count);

#if defined(__GNUC__)
#pragma GCC visibility pop
#endif

#endif /* TRI_NODE_KERNEL_H */
