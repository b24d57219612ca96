/*
 * The records pass (records()): per chunk, the rows of polynomial() and finish() as they run
 * them, written as float32 into the caller's output records with the fields they carry, and
 * the float64 errors. A call returns the first row that needs the general path (or N): the
 * caller then takes the general path for the whole frame.
 */
#include "kernel.h"

/*
 * finish_chunk for records_chunk: the same IEEE operations for what a record keeps (the point
 * and its error), without the outputs it does not (unit vectors, validity flags) and without
 * finish_chunk's per-row branch, every row with ok set. Writes x, y, z and the error as float32
 * into rec (4 floats a row) and the float64 error into error. Returns m, or the first row that
 * is not valid (the validity tests included), not in front of both cameras or without a finite
 * error (rec and error are then partly written). Pixels and X are by columns, as
 * polynomial_chunk reads and writes them.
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
    /* Stage 2: reprojection error, cheirality and validity (finish_chunk's stage 2). */
    for (int i = 0; i < m; ++i) {
        double e, d0, d1;
        int64_t front = reproject_row(P0, P1, facts, h0[i], h1[i], h2[i], h3[i], cu0[i], cv0[i],
                                      cu1[i], cv1[i], &e, &d0, &d1);
        okay[i] &= front & valid_row(facts, h0[i], h1[i], h2[i], h3[i], d0, d1) & FINITE(e);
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
 * One chunk of records_rows: m rows of float64 pixel columns u0, v0, u1, v1. Returns m, or the
 * first row that needs the general path (then out and error are partly written). The checks
 * are branch-free scans of the chunk; only a chunk that fails one looks for the row.
 */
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
        int done = records_chunk(F, e0, e1, P0, P1, facts, px[0], px[1], px[2], px[3], m,
                                 max_pixel, out + lo * itemsize, itemsize, error + lo,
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

/* Once every row is done: the median of the errors, if asked for (0 if out of memory). */
int records_median(records_args *a)
{
    if (a->sample <= 0 || a->first_bad != a->n)
        return 1;
    int no_memory = 0;
    *a->median = sample_median_of(a->error, a->n, a->sample, &no_memory);
    return !no_memory;
}

/* Rows [lo, hi) of a records() call (a range_fn); a row that fails lowers first_bad. */
void records_range(void *ctx, Py_ssize_t lo, Py_ssize_t hi)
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

/* Release the buffers of records() (count of them). */
void release_buffers(Py_buffer *b, int count)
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
int records_arguments(PyObject *args, Py_buffer b[RECORDS_BUFFERS], records_args *a,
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
        b[5].len != 8 * FACTS || b[7].shape[0] != n || b[9].len != 8 * n || n == 0 ||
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
PyObject *py_records(PyObject *self, PyObject *args)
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
