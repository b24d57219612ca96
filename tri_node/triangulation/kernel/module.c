/*
 * The module tri_node.triangulation._kernel: the buffer checks its functions share, its
 * method table and its initialisation.
 */
#include "kernel.h"

/* ---- Buffer checks ---------------------------------------------------------------------- */

/*
 * Whether a buffer holds native float64 or float32 values: format "d" / "f", maybe after "@",
 * "=" or the host's own byte-order mark (numpy writes "=f" for an unaligned native array and
 * "<f" for an explicitly little-endian one, e.g. a PointField's type).
 */
int native_float(const Py_buffer *b)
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

/* Whether buf holds items * itemsize bytes; else ValueError naming it, and 0. */
int check_len(const Py_buffer *buf, Py_ssize_t items, Py_ssize_t itemsize, const char *name)
{
    if (buf->len != items * itemsize) {
        PyErr_Format(PyExc_ValueError, "%s: expected %zd bytes, got %zd", name,
                     items * itemsize, buf->len);
        return 0;
    }
    return 1;
}

/* Release each of count buffers. */
void release_all(Py_buffer **buffers, size_t count)
{
    for (size_t i = 0; i < count; ++i)
        PyBuffer_Release(buffers[i]);
}

/* ---- views_finish (its rows are in multiview.c) ---------------------------------------- */

/*
 * views_finish(P, facts, xs, X, status, unit, valid, points, error, in_front[, threads]): the
 * derived fields of a views() result, X (N, 4) solved (VIEW_FALLBACK rows included); a row
 * is used where status is not VIEW_UNUSABLE and X is finite. facts: see kernel.h.
 */
PyObject *py_views_finish(PyObject *self, PyObject *args)
{
    (void)self;
    Py_buffer P, facts, xs, X, status, unit, valid, points, error, in_front;
    int threads = 1;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*w*w*w*w*w*|i", &P, &facts, &xs, &X, &status, &unit,
                          &valid, &points, &error, &in_front, &threads))
        return NULL;
    Py_buffer *all[] = {&P, &facts, &xs, &X, &status, &unit, &valid, &points, &error, &in_front};
    PyObject *result = NULL;
    const double *fd = facts.buf;
    Py_ssize_t V = P.len / 96, n = status.len, K = 0, C = 0;
    if (facts.len >= (Py_ssize_t)(VFACT_HEAD * sizeof(double))) {
        K = (Py_ssize_t)fd[VFACT_PAIRS];
        C = fd[VFACT_CENTRES] != 0.0 ? V : 0;
    }
    if (V < 2 || V > VIEWS_MAX || P.len != 96 * V || K < 0 || K > V * (V - 1) / 2 ||
        facts.len < (Py_ssize_t)(VFACT_HEAD * sizeof(double)) || fd[VFACT_V] != (double)V) {
        PyErr_Format(PyExc_ValueError, "views_finish: P must hold 2 to %d cameras (3, 4) "
                     "float64 and facts their view facts", VIEWS_MAX);
    } else if (check_len(&facts, VFACT_HEAD + 4 * V + 16 + 19 * K + 16 * C, 8, "facts") &&
               check_len(&xs, 2 * V * n, 8, "xs") && check_len(&X, 4 * n, 8, "X") &&
               check_len(&unit, 4 * n, 8, "unit") && check_len(&valid, n, 1, "valid") &&
               check_len(&points, 3 * n, 8, "points") && check_len(&error, n, 8, "error") &&
               check_len(&in_front, n, 1, "in_front")) {
        const double *d = fd + VFACT_HEAD;
        vfinish_args a = {P.buf, xs.buf, X.buf, status.buf, n,
                          {(int)V, (int)K, fd[VFACT_OFF] == 3.0 ? 3 : 2, C != 0,
                           fd[VFACT_CENTRE_TOL], d, d + V, d + 2 * V, d + 3 * V, d + 4 * V,
                           d + 4 * V + 16, d + 4 * V + 16 + 19 * K},
                          unit.buf, points.buf, error.buf, valid.buf, in_front.buf};
        int bad = 0;
        for (Py_ssize_t k = 0; k < K; ++k) {
            double i = a.f.pairs[19 * k], j = a.f.pairs[19 * k + 1];
            bad |= !(i >= 0 && i < j && j < (double)V);
        }
        if (bad) {
            PyErr_SetString(PyExc_ValueError, "views_finish: facts name a pair of no cameras");
        } else {
            Py_BEGIN_ALLOW_THREADS
            parallel_rows(vfinish_range, &a, n, threads);
            Py_END_ALLOW_THREADS
            result = Py_None;
            Py_INCREF(result);
        }
    }
    release_all(all, sizeof all / sizeof all[0]);
    return result;
}

/* ---- The module ------------------------------------------------------------------------- */

static PyMethodDef methods[] = {
    {"polynomial", py_polynomial, METH_VARARGS,
     "polynomial(F, e0, e1, P0, P1, x0, x1, X, status[, threads]): certified fast path of the\n"
     "Polynomial method and the ray intersection, row by row. Status per row: 0 done (X written),\n"
     "1 unusable (X NaN), 2 to be solved by the numpy root set."},
    {"lindstrom", py_lindstrom, METH_VARARGS,
     "lindstrom(F, P0, P1, x0, x1, X, status[, threads]): Lindstrom's two iterations, their\n"
     "stationarity test and the ray intersection, row by row. Status per row: 0 done (X written),\n"
     "2 to be solved by the numpy code (not stationary, or x0 on its epipole)."},
    {"finish", py_finish, METH_VARARGS,
     "finish(P0, P1, facts, x0, x1, X, ok, unit, valid, points, error, in_front[, threads]):\n"
     "derived fields of a two-view result, its validity tests included; facts: the 25 values of\n"
     "CameraFacts.packed (sign det M, |P row 3|, the depth and rounding floors, the baseline's line\n"
     "matrix and its squared tolerance; see kernel.h)."},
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
    {"frames", py_frames, METH_VARARGS,
     "frames(u0, v0, u1, v1, sample) -> ((k, cu, cv), (k, cu, cv)): the quantised normalising\n"
     "frames of both images, _polynomial._quantised(*_normalising(u, v)) for each."},
    {"image_frames", py_image_frames, METH_VARARGS,
     "image_frames(xs, seen, V, sample, frames): the quantised frame of each image of the V\n"
     "views of xs ((V, S, 2) float64), from (a sample of at most `sample` of) the rows its view\n"
     "saw (seen (V, S) uint8), into frames ((V, 3) float64)."},
    {"views", py_views, METH_VARARGS,
     "views(P, C, xs, F, E, pair_ok, optimal, max_pixel, X, status[, threads[, dlt[, left,\n"
     "left_n]]]): triangulation from V >= 2 views with missing observations, row by row: the\n"
     "DLT (optimal 0) or the minimum of the summed squared reprojection errors (optimal 1).\n"
     "Status per row: 0 done, 1 not converged, 2 unusable (X NaN), 3 to be solved by the numpy\n"
     "code; left (L, 2) int64 and left_n: the (row, pair) further starts left to the caller."},
    {"refine", py_refine, METH_VARARGS,
     "refine(P, xs, X0, X, converged, cost[, threads]): Levenberg-Marquardt from the starts X0\n"
     "(N, 4) for the rows of xs (V, N, 2; non-finite: not observed), as _multiview.refine:\n"
     "unit end points, whether each converged (uint8) and its cost (inf: infinite start)."},
    {"views_finish", py_views_finish, METH_VARARGS,
     "views_finish(P, facts, xs, X, status, unit, valid, points, error, in_front[, threads]):\n"
     "derived fields of a views() result (build_result and the Triangulation fields points,\n"
     "reprojection_error, in_front); a row is used where status is not 2 and X is finite."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_kernel", "Compiled per-row kernels of the core.", -1,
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
