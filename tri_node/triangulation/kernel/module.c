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

/* ---- The module ------------------------------------------------------------------------- */

static PyMethodDef methods[] = {
    {"polynomial", py_polynomial, METH_VARARGS,
     "polynomial(F, e0, e1, P0, P1, x0, x1, X, status[, threads]): certified fast path of the\n"
     "Polynomial method and the ray intersection, row by row. Status per row: 0 done (X written),\n"
     "1 unusable (X NaN), 2 to be solved by the numpy root set."},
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
    {"views", py_views, METH_VARARGS,
     "views(P, C, xs, F, E, pair_ok, optimal, max_pixel, X, status[, threads]): triangulation\n"
     "from V >= 2 views with missing observations, row by row: the DLT (optimal 0) or the\n"
     "minimum of the summed squared reprojection errors (optimal 1). Status per row: 0 done,\n"
     "1 not converged, 2 unusable (X NaN), 3 to be solved by the numpy code."},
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
