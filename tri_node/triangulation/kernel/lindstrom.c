/*
 * Lindstrom's two iterations and the ray intersection (lindstrom()): the numpy code of
 * _lindstrom.py (lindstrom_columns) and _core.py (intersect_corrected), CHUNK rows at a time.
 * A row that numpy would hand on (not stationary after two iterations: the Polynomial method
 * solves it; x0 on its epipole: the linear method) is flagged ROW_FALLBACK and the caller
 * gives it to numpy.
 */
#include "kernel.h"

/* _lindstrom.STATIONARY_TOL */
#define STATIONARY_TOL 1e-10

/* Smallest root mu of c - 2 half_lin mu + quad mu^2 = 0; NaN if there is none (_step). */
ALWAYS_INLINE double lindstrom_step(double c, double quad, double half_lin)
{
    double disc = half_lin * half_lin - quad * c;
    return c / (half_lin + copysign(sqrt(disc), half_lin));
}

/*
 * Lindstrom's two iterations (lindstrom_columns: the same operations in the same order) and
 * the intersection for the n rows of a chunk, pixels and points by columns as in
 * polynomial_chunk; a row is done if it is stationary to STATIONARY_TOL and its intersection
 * fixes a point.
 */
ROW_LOOPS void lindstrom_chunk(const double *restrict F, const double *restrict P0,
                               const double *restrict P1, const double *restrict cu0,
                               const double *restrict cv0, const double *restrict cu1,
                               const double *restrict cv1, int n, double *restrict X,
                               uint8_t *restrict status)
{
    double ru0[CHUNK], rv0[CHUNK], ru1[CHUNK], rv1[CHUNK];
    int64_t done[CHUNK];
    const double f00 = F[0], f01 = F[1], f10 = F[3], f11 = F[4];
    for (int i = 0; i < n; ++i) {
        double u0 = cu0[i], v0 = cv0[i], u1 = cu1[i], v1 = cv1[i];
        /* Gradients of c = x1^T F x0 with respect to the pixels of x0 and of x1. */
        double n0x = (f00 * u1 + f10 * v1) + F[6];
        double n0y = (f01 * u1 + f11 * v1) + F[7];
        double n1x = (f00 * u0 + f01 * v0) + F[2];
        double n1y = (f10 * u0 + f11 * v0) + F[5];
        double c = (u1 * n1x + v1 * n1y) + ((F[6] * u0 + F[7] * v0) + F[8]);
        /* Iteration 1: the corrections mu n. */
        double quad = n1x * (f00 * n0x + f01 * n0y) + n1y * (f10 * n0x + f11 * n0y);
        double mu = lindstrom_step(
            c, quad, 0.5 * (((n0x * n0x + n0y * n0y) + n1x * n1x) + n1y * n1y));
        double d0x = mu * n0x, d0y = mu * n0y, d1x = mu * n1x, d1y = mu * n1y;
        double m0x = n0x - (f00 * d1x + f10 * d1y);
        double m0y = n0y - (f01 * d1x + f11 * d1y);
        double m1x = n1x - (f00 * d0x + f01 * d0y);
        double m1y = n1y - (f10 * d0x + f11 * d0y);
        /* Iteration 2: the corrections mu m. */
        quad = m1x * (f00 * m0x + f01 * m0y) + m1y * (f10 * m0x + f11 * m0y);
        mu = lindstrom_step(c, quad,
                            0.5 * (((n0x * m0x + n0y * m0y) + n1x * m1x) + n1y * m1y));
        /* Stationarity: the corrections parallel to the constraint's gradient g there. */
        double g0x = n0x - mu * (f00 * m1x + f10 * m1y);
        double g0y = n0y - mu * (f01 * m1x + f11 * m1y);
        double g1x = n1x - mu * (f00 * m0x + f01 * m0y);
        double g1y = n1y - mu * (f10 * m0x + f11 * m0y);
        double dot = ((m0x * g0x + m0y * g0y) + m1x * g1x) + m1y * g1y;
        double mm = ((m0x * m0x + m0y * m0y) + m1x * m1x) + m1y * m1y;
        double gg = ((g0x * g0x + g0y * g0y) + g1x * g1x) + g1y * g1y;
        done[i] = mm * gg - dot * dot <= STATIONARY_TOL * (mm * gg);
        ru0[i] = u0 - mu * m0x;
        rv0[i] = v0 - mu * m0y;
        ru1[i] = u1 - mu * m1x;
        rv1[i] = v1 - mu * m1y;
    }
    intersect_rows(F, P0, P1, ru0, rv0, ru1, rv1, n, X, done);
    for (int i = 0; i < n; ++i)
        status[i] = (uint8_t)(done[i] ? ROW_DONE : ROW_FALLBACK);
}

/*
 * lindstrom(F, P0, P1, x0, x1, X, status[, threads]): the rows of x0, x1 ((N, 2) float64)
 * into X ((N, 4) float64) and status (N uint8).
 */
PyObject *py_lindstrom(PyObject *self, PyObject *args)
{
    (void)self;
    Py_buffer F, P0, P1, x0, x1, X, status;
    int threads = 1;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*w*w*|i", &F, &P0, &P1, &x0, &x1, &X, &status,
                          &threads))
        return NULL;
    Py_buffer *all[] = {&F, &P0, &P1, &x0, &x1, &X, &status};
    PyObject *result = NULL;
    Py_ssize_t n = status.len;
    if (check_len(&F, 9, 8, "F") && check_len(&P0, 12, 8, "P0") && check_len(&P1, 12, 8, "P1") &&
        check_len(&x0, 2 * n, 8, "x0") && check_len(&x1, 2 * n, 8, "x1") &&
        check_len(&X, 4 * n, 8, "X")) {
        pair_args a = {F.buf, NULL, NULL, P0.buf, P1.buf, x0.buf, x1.buf, X.buf, status.buf, 1};
        Py_BEGIN_ALLOW_THREADS
        pair_rows(&a, n, threads);
        Py_END_ALLOW_THREADS
        result = Py_None;
        Py_INCREF(result);
    }
    release_all(all, sizeof all / sizeof all[0]);
    return result;
}
