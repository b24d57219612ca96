/*
 * The derived fields of a two-view result (finish()): _result.build_result (its validity tests
 * included) and the Triangulation fields points, reprojection_error and in_front, CHUNK rows
 * at a time (the row maths, unit_row, reproject_row and valid_row, are in kernel.h: records.c
 * inlines them too).
 */
#include "kernel.h"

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
    /* Stage 2: reprojection error, cheirality (bit 2) and the validity tests (bit 3). */
    for (int i = 0; i < n; ++i) {
        double d0, d1;
        int64_t front = reproject_row(P0, P1, facts, h0[i], h1[i], h2[i], h3[i], x0[2 * i],
                                      x0[2 * i + 1], x1[2 * i], x1[2 * i + 1], &e[i], &d0, &d1);
        int64_t determined = valid_row(facts, h0[i], h1[i], h2[i], h3[i], d0, d1);
        code[i] |= (int)((front << 2) | (determined << 3));
    }
    /* Stage 3: the outputs, NaN where invalid (rows are rarely invalid: a branch is cheap). */
    for (int i = 0; i < n; ++i) {
        int c = code[i];
        int good = c & 1, is_valid = (c >> 1) & (c >> 3) & 1;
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
 * finish(P0, P1, facts, x0, x1, X, ok, unit, valid, points, error, in_front[, threads]): the
 * rows of X ((N, 4) float64) where ok (N uint8) is set, the others NaN and invalid.
 */
PyObject *py_finish(PyObject *self, PyObject *args)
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
        check_len(&facts, FACTS, 8, "facts") && check_len(&x0, 2 * n, 8, "x0") &&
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
