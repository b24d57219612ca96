/*
 * The Polynomial method's certified fast path and the ray intersection (polynomial()): the
 * numpy code of _polynomial.py (correct_columns, _solve, _certify) and _core.py
 * (intersect_corrected), CHUNK rows at a time.
 */
#include "kernel.h"

#define AT_EPIPOLE (16.0 * EPS)
#define NEWTON_STEPS 3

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
 * SIMD lanes; the arithmetic of each row is exactly the numpy code's (see kernel.h).
 *
 * Image A is the one whose point carries the pencil parameter: image 0 unless `swap`
 * (correct_columns); then F is transposed and the roles of the epipoles exchange (_solve).
 *
 * Pixels and points are by columns: row i is (cu0[i], cv0[i]) and (cu1[i], cv1[i]), its point
 * X[i], X[CHUNK + i], X[2 * CHUNK + i], X[3 * CHUNK + i]. Columns, 64-bit flags and the status
 * bytes written after the last stage keep the vector loops free of shuffles and of mixed
 * element widths.
 *
 * The square roots and divisions of a row form long dependent chains (stage 1a's distances,
 * the Newton steps, stage 3a's certificate): those stages are loops of their own, and the
 * Newton steps run four rows side by side, so that the core has independent work while a
 * chain waits (each the same operations on each row, so the same bits).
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

    /* Stage 4: ray intersection (intersect_corrected); swap: whether the row is done. */
    intersect_rows(F, P0, P1, uA, vA, uB, vB, n, X, swap);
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
ROW_LOOPS void polynomial_chunk(const double *restrict F, const double *restrict e0,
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

/* The rows [lo, hi) of a two-view call, CHUNK at a time: pixels gathered into columns. */
static void pair_range(void *ctx, Py_ssize_t lo, Py_ssize_t hi)
{
    const pair_args *a = ctx;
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
        if (a->lindstrom)
            lindstrom_chunk(a->F, a->P0, a->P1, px[0], px[1], px[2], px[3], m, cols,
                            a->status + start);
        else
            polynomial_chunk(a->F, a->e0, a->e1, a->P0, a->P1, px[0], px[1], px[2], px[3], m,
                             cols, a->status + start);
        double *X = a->X + 4 * start;
        for (int i = 0; i < m; ++i)
            for (int k = 0; k < 4; ++k)
                X[4 * i + k] = cols[k * CHUNK + i];
    }
}

void pair_rows(pair_args *a, Py_ssize_t n, int threads)
{
    parallel_rows(pair_range, a, n, threads);
}

/*
 * polynomial(F, e0, e1, P0, P1, x0, x1, X, status[, threads]): the rows of x0, x1 ((N, 2)
 * float64) into X ((N, 4) float64) and status (N uint8).
 */
PyObject *py_polynomial(PyObject *self, PyObject *args)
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
        pair_args a = {F.buf, e0.buf, e1.buf, P0.buf, P1.buf, x0.buf, x1.buf, X.buf,
                       status.buf, 0};
        Py_BEGIN_ALLOW_THREADS
        pair_rows(&a, n, threads);
        Py_END_ALLOW_THREADS
        result = Py_None;
        Py_INCREF(result);
    }
    release_all(all, sizeof all / sizeof all[0]);
    return result;
}
