/*
 * The derived fields of an N-view result (views_finish(), vfinish_chunk), as _result.
 * build_result and Triangulation compute them from the points views() found: the unit points,
 * the validity tests (_validity._exact and _combine, the same operations in the same order),
 * points, reprojection_error and in_front (the reprojections summed in a fixed order rather
 * than by BLAS: the same to rounding).
 */
#include "kernel.h"

/* Loops over the 3 or 4 coordinates of a point, unrolled (as in multiview.c). */
#define UNROLL _Pragma("GCC unroll 16")

/* Row r of W (4x4, row-major) times the unit rows h, summed left to right (_validity). */
#define ROW_DOT(W, r, h, i)                                                                 \
    ((((W)[4 * (r)] * h[0][i] + (W)[4 * (r) + 1] * h[1][i]) + (W)[4 * (r) + 2] * h[2][i]) +  \
     (W)[4 * (r) + 3] * h[3][i])

/* The squared norms of rows :off and off: of W h (_validity._components). */
ALWAYS_INLINE void components(const double *W, int off, double (*h)[CHUNK], int i, double *gg,
                              double *hh)
{
    double c0 = ROW_DOT(W, 0, h, i), c1 = ROW_DOT(W, 1, h, i);
    double c2 = ROW_DOT(W, 2, h, i), c3 = ROW_DOT(W, 3, h, i);
    *gg = off == 3 ? (c0 * c0 + c1 * c1) + c2 * c2 : c0 * c0 + c1 * c1;
    *hh = off == 3 ? c3 * c3 : c2 * c2 + c3 * c3;
}

/*
 * _result.build_result (its validity tests: _validity._exact and _combine) and the fields
 * points, reprojection_error and in_front of Triangulation for the m rows from `start`.
 */
ROW_LOOPS static void vfinish_chunk(const vfinish_args *a, Py_ssize_t start, int m)
{
    const view_facts *f = &a->f;
    double h[4][CHUNK], tt[CHUNK], acc[CHUNK], count[CHUNK];
    int64_t good[CHUNK], pass[CHUNK], front[CHUNK], base[CHUNK], seen[CHUNK];
    for (int i = 0; i < m; ++i) {
        const double *x = a->X + 4 * (start + i);
        double r[4];
        int64_t c = unit_row(x[0], x[1], x[2], x[3], r);
        int64_t ok = (a->status[start + i] != VIEW_UNUSABLE) & FINITE(x[0]) & FINITE(x[1]) &
                     FINITE(x[2]) & FINITE(x[3]);
        good[i] = ok & c;
        pass[i] = ok & (c >> 1);
        UNROLL
        for (int k = 0; k < 4; ++k)
            h[k][i] = r[k];
        double gg, hh;
        components(f->frame, f->off, h, i, &gg, &hh);
        tt[i] = gg + hh;
        acc[i] = count[i] = 0.0;
        front[i] = 1;
        base[i] = 0;
    }
    for (int w = 0; w < f->V; ++w) {
        const double *p = a->P + 12 * w, *x = a->xs + 2 * ((Py_ssize_t)w * a->n + start);
        const double det = f->det[w], row3 = 1e-12 * f->row3[w];
        const double floor2 = f->floor2[w], round2 = f->round2[w];
        for (int i = 0; i < m; ++i) {
            double u = x[2 * i], v = x[2 * i + 1];
            int64_t s = FINITE(u) & FINITE(v);
            double y0 = ((p[0] * h[0][i] + p[1] * h[1][i]) + p[2] * h[2][i]) + p[3] * h[3][i];
            double y1 = ((p[4] * h[0][i] + p[5] * h[1][i]) + p[6] * h[2][i]) + p[7] * h[3][i];
            double y2 = ((p[8] * h[0][i] + p[9] * h[1][i]) + p[10] * h[2][i]) + p[11] * h[3][i];
            double du = y0 / y2 - u, dv = y1 / y2 - v;
            acc[i] += s ? du * du + dv * dv : 0.0;
            count[i] += s ? 1.0 : 0.0;
            front[i] &= !s | ((det * y2) * h[3][i] > row3);
            pass[i] &= !s | (y2 * y2 > floor2 * tt[i] + round2);
            seen[i] = s;
        }
        if (f->centres)
            for (int i = 0; i < m; ++i) {
                double gg, hh;
                components(f->cmat + 16 * w, 3, h, i, &gg, &hh);
                pass[i] &= !seen[i] | (gg > f->centre_tol2 * (gg + hh));
            }
    }
    /* A baseline: a pair of observing views whose line the point is off. The pairs in order
     * until every row has one (a rig of many cameras has far more pairs than it needs). */
    for (int k = 0; k < f->K; ++k) {
        const double *pk = f->pairs + 19 * k;
        const double *xi = a->xs + 2 * ((Py_ssize_t)pk[0] * a->n + start);
        const double *xj = a->xs + 2 * ((Py_ssize_t)pk[1] * a->n + start);
        const double tol2 = pk[2];
        int64_t all = 1;
        for (Py_ssize_t i = 0; i < m; ++i) { /* 2 i cannot wrap: a plain stride, no gather */
            double gg, hh;
            components(pk + 3, 2, h, i, &gg, &hh);
            int64_t both = FINITE(xi[2 * i]) & FINITE(xi[2 * i + 1]) & FINITE(xj[2 * i]) &
                           FINITE(xj[2 * i + 1]);
            base[i] |= both & (gg > tol2 * (gg + hh));
            all &= base[i];
        }
        if (all)
            break;
    }
    double *restrict unit = a->unit + 4 * start, *restrict points = a->points + 3 * start;
    double *restrict error = a->error + start;
    uint8_t *restrict valid = a->valid + start, *restrict in_front = a->in_front + start;
    for (int i = 0; i < m; ++i) {
        int64_t ok = pass[i] & base[i];
        valid[i] = (uint8_t)ok;
        in_front[i] = (uint8_t)(ok & front[i]);
        error[i] = ok ? sqrt(acc[i] / count[i]) : NAN;
    }
    for (int i = 0; i < m; ++i) {
        int64_t ok = pass[i] & base[i];
        UNROLL
        for (int k = 0; k < 4; ++k)
            unit[4 * i + k] = good[i] ? h[k][i] : NAN;
        UNROLL
        for (int k = 0; k < 3; ++k)
            points[3 * i + k] = ok ? h[k][i] / h[3][i] : NAN;
    }
}

void vfinish_range(void *ctx, Py_ssize_t lo, Py_ssize_t hi)
{
    for (Py_ssize_t start = lo; start < hi; start += CHUNK)
        vfinish_chunk(ctx, start, (int)(hi - start < CHUNK ? hi - start : CHUNK));
}
