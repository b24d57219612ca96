/*
 * Triangulation from V >= 2 views with missing observations (views()): the numpy code of
 * _multiview.py (_optimal, refine, _widest_pairs) and _linear.py (linear_eigen_views), row by
 * row, CHUNK rows at a time.
 *
 * Unlike the two-view kernels these rows are not bit-identical to numpy's: numpy's DLT works on
 * a QR factor of the equations and sums in BLAS order. Every step is the same computation with
 * the same tests and constants, so a row agrees with numpy's to rounding; a row that either
 * path could only finish by another route (a DLT the Newton certificate does not accept, a pair
 * that the Polynomial fast path does not finish) is flagged VIEW_FALLBACK and the caller solves
 * it with numpy. A row whose minimum costs more than MULTI_START_COST square pixels per
 * observing view (an outlier among its observations) is searched from more starts here too
 * (multi_start, _multiview._multi_start).
 *
 * Its DLT (dlt_chunk()) is in views_dlt.c, its derived fields (views_finish()) in views_finish.c,
 * the entry point refine() (refine_rows() from given starts) in views_refine.c.
 */
#include "kernel.h"

/* The constants of _multiview.py (Levenberg-Marquardt). */
#define LM_MAX_ITER 100
#define STEP_TOL 1e-10
#define ROUNDING 64.0
#define POLISH_FTOL 1e-11
#define MAX_POLISH 5
#define MU_START 1e-3
#define MU_MAX 1e12
#define MULTI_START_COST 100.0
#define MULTI_START_ALL_PAIRS 6

typedef struct {
    int V, optimal;
    Py_ssize_t n;
    double max_pixel;
    const double *P;       /* (V, 3, 4) cameras */
    const double *C;       /* (V, 4) unit centres */
    const double *xs;      /* (V, N, 2) pixels */
    const double *F;       /* (K, 3, 3) prepared fundamental matrices of the pairs */
    const double *E;       /* (K, 2, 3) their conditioned epipoles */
    const uint8_t *pair_ok; /* (K,) the pair has distinct centres */
    const double *dlt;     /* (N, 4) the rows' DLT points, given (or NULL: computed here) */
    double *X;             /* (N, 4) out */
    uint8_t *status;       /* (N,) out */
    int64_t *left;         /* (left_cap, 2) out: further starts left to the caller, or NULL */
    Py_ssize_t left_cap;
    int64_t *left_n;       /* how many were left (may exceed left_cap: those rows are flagged) */
} views_args;

/* Complete unrolling of the small loops inside row loops, so that the row loops vectorise. */
#define UNROLL _Pragma("GCC unroll 16")

/* ---- The rows, CHUNK at a time ----------------------------------------------------------- */

/* Sum of squared pixel distances of the unit rows X over the observing views (inf if not
 * finite), for the first n rows of px. */
ALWAYS_INLINE void costs(const double *P, int V, const chunk_pixels *px, int n,
                         const double (*X)[CHUNK], double *restrict out)
{
    for (int i = 0; i < n; ++i)
        out[i] = 0.0;
    for (int w = 0; w < V; ++w) {
        const double *p = P + 12 * w;
        for (int i = 0; i < n; ++i) {
            double y0 = ((p[0] * X[0][i] + p[1] * X[1][i]) + p[2] * X[2][i]) + p[3] * X[3][i];
            double y1 = ((p[4] * X[0][i] + p[5] * X[1][i]) + p[6] * X[2][i]) + p[7] * X[3][i];
            double y2 = ((p[8] * X[0][i] + p[9] * X[1][i]) + p[10] * X[2][i]) + p[11] * X[3][i];
            double inv_w = 1.0 / y2;
            double du = y0 * inv_w - px->u[w][i], dv = y1 * inv_w - px->v[w][i];
            double sq = du * du + dv * dv;
            out[i] += px->seen[w][i] ? sq : 0.0;
        }
    }
    for (int i = 0; i < n; ++i)
        out[i] = FINITE(out[i]) ? out[i] : INFINITY;
}

/* Solve M x = b for symmetric positive definite 3x3 M by Cholesky (_multiview._solve_spd3);
 * M by its entries m00, m10, m11, m20, m21, m22. */
ALWAYS_INLINE int64_t solve_spd3(double m00, double m10, double m11, double m20, double m21,
                                 double m22, const double b[3], double x[3])
{
    double l00 = sqrt(m00);
    double l10 = m10 / l00, l20 = m20 / l00;
    double d1 = m11 - l10 * l10;
    double l11 = sqrt(d1);
    double l21 = (m21 - l20 * l10) / l11;
    double d2 = (m22 - l20 * l20) - l21 * l21;
    double l22 = sqrt(d2);
    double y0 = b[0] / l00;
    double y1 = (b[1] - l10 * y0) / l11;
    double y2 = ((b[2] - l20 * y0) - l21 * y1) / l22;
    x[2] = y2 / l22;
    x[1] = (y1 - l21 * x[2]) / l11;
    x[0] = ((y0 - l10 * x[1]) - l20 * x[2]) / l00;
    return (m00 > 0) & (d1 > 0) & (d2 > 0) & FINITE(x[0]) & FINITE(x[1]) & FINITE(x[2]);
}

/* Packed row i stops: its unit point, whether it converged and its cost go to its row. */
static inline void lm_leave(const lm_rows *s, int i, double *restrict X_out,
                            int64_t *restrict conv, double *restrict cost_out,
                            const int64_t *finished)
{
    int row = s->row[i];
    for (int k = 0; k < 4; ++k)
        X_out[4 * row + k] = s->X[k][i];
    conv[row] = finished[i];
    cost_out[row] = s->cost[i];
}

/* Copy row `from` of the packed rows to `to` (to <= from). */
static void lm_move(lm_rows *s, int V, int to, int from)
{
    UNROLL
    for (int k = 0; k < 4; ++k)
        s->X[k][to] = s->X[k][from];
    s->cost[to] = s->cost[from];
    s->mu[to] = s->mu[from];
    s->polished[to] = s->polished[from];
    s->row[to] = s->row[from];
    copy_pixel_row(&s->px, to, &s->px, from, V);
}

/*
 * Levenberg-Marquardt on the unit sphere (_multiview.refine) for the n packed rows of s, whose
 * unit starts have finite cost: each step moves X in the orthonormal basis Q of its tangent
 * space given by the Householder reflection of X, with the steps, tests and constants of
 * refine. The Gauss-Newton matrix is Q^T (J^T J) Q with J^T J summed over the views (numpy
 * forms J Q first: the same matrix to rounding). Rows that stop leave the packed set; their
 * unit point goes to X[4 * row], whether they converged to conv[row] and their cost to
 * cost_out[row].
 */
ALWAYS_INLINE void lm_chunk(const double *P, int V, lm_rows *s, int n, double *restrict X_out,
                            int64_t *restrict conv, double *restrict cost_out)
{
    double Q[4][3][CHUNK], N[10][CHUNK], b[4][CHUNK], noise[CHUNK], T[4][CHUNK], tc[CHUNK];
    int64_t small[CHUNK], polish[CHUNK], solved[CHUNK], finished[CHUNK], stop[CHUNK];
    for (int it = 0; it < LM_MAX_ITER && n > 0; ++it) {
        /* The tangent bases. */
        for (int i = 0; i < n; ++i) {
            double x0 = s->X[0][i], x1 = s->X[1][i], x2 = s->X[2][i], x3 = s->X[3][i];
            /* The first largest |X_k| and its sign. */
            int64_t m1 = fabs(x1) > fabs(x0);
            double top = m1 ? fabs(x1) : fabs(x0), at = m1 ? x1 : x0;
            int64_t m2 = fabs(x2) > top;
            top = m2 ? fabs(x2) : top;
            at = m2 ? x2 : at;
            int64_t m3 = fabs(x3) > top;
            at = m3 ? x3 : at;
            int64_t big = m3 ? 3 : m2 ? 2 : m1 ? 1 : 0;
            double sign = at >= 0 ? 1.0 : -1.0;
            double h[4] = {big == 0 ? x0 + sign : x0, big == 1 ? x1 + sign : x1,
                           big == 2 ? x2 + sign : x2, big == 3 ? x3 + sign : x3};
            double hh = ((h[0] * h[0] + h[1] * h[1]) + h[2] * h[2]) + h[3] * h[3];
            /* Column c of Q is column c (c < big) or c + 1 of I - 2 h h^T / hh. */
            UNROLL
            for (int r = 0; r < 4; ++r) {
                double e0 = (r == 0 ? 1.0 : 0.0) - ((2.0 * h[r]) * h[0]) / hh;
                double e1 = (r == 1 ? 1.0 : 0.0) - ((2.0 * h[r]) * h[1]) / hh;
                double e2 = (r == 2 ? 1.0 : 0.0) - ((2.0 * h[r]) * h[2]) / hh;
                double e3 = (r == 3 ? 1.0 : 0.0) - ((2.0 * h[r]) * h[3]) / hh;
                Q[r][0][i] = big > 0 ? e0 : e1;
                Q[r][1][i] = big > 1 ? e1 : e2;
                Q[r][2][i] = big > 2 ? e2 : e3;
            }
        }
        /* J^T J, J^T r and the cost's rounding estimate, summed over the views. */
        for (int i = 0; i < n; ++i) {
            UNROLL
            for (int k = 0; k < 10; ++k)
                N[k][i] = 0.0;
            UNROLL
            for (int k = 0; k < 4; ++k)
                b[k][i] = 0.0;
            noise[i] = 0.0;
        }
        for (int w = 0; w < V; ++w) {
            const double *p = P + 12 * w;
            for (int i = 0; i < n; ++i) {
                double x0 = s->X[0][i], x1 = s->X[1][i], x2 = s->X[2][i], x3 = s->X[3][i];
                double y0 = ((p[0] * x0 + p[1] * x1) + p[2] * x2) + p[3] * x3;
                double y1 = ((p[4] * x0 + p[5] * x1) + p[6] * x2) + p[7] * x3;
                double y2 = ((p[8] * x0 + p[9] * x1) + p[10] * x2) + p[11] * x3;
                double inv_w = 1.0 / y2;
                double pu = y0 * inv_w, pv = y1 * inv_w;
                int64_t seen = s->px.seen[w][i];
                double u = s->px.u[w][i], v = s->px.v[w][i];
                double ru = seen ? pu - u : 0.0, rv = seen ? pv - v : 0.0;
                double ju[4], jv[4];
                UNROLL
                for (int k = 0; k < 4; ++k) {
                    ju[k] = seen ? (p[k] - pu * p[8 + k]) * inv_w : 0.0;
                    jv[k] = seen ? (p[4 + k] - pv * p[8 + k]) * inv_w : 0.0;
                }
                int q = 0;
                UNROLL
                for (int k = 0; k < 4; ++k)
                    UNROLL
                    for (int l = k; l < 4; ++l, ++q)
                        N[q][i] += ju[k] * ju[l] + jv[k] * jv[l];
                UNROLL
                for (int k = 0; k < 4; ++k)
                    b[k][i] += ju[k] * ru + jv[k] * rv;
                noise[i] += fabs(ru) * (fabs(u) + 1.0) + fabs(rv) * (fabs(v) + 1.0);
            }
        }
        /* The undamped and damped steps and the trial points. */
        for (int i = 0; i < n; ++i) {
            double M[4][4];
            int q = 0;
            UNROLL
            for (int k = 0; k < 4; ++k)
                UNROLL
                for (int l = k; l < 4; ++l, ++q)
                    M[k][l] = M[l][k] = N[q][i];
            double MQ[4][3], H[3][3], g[3];
            UNROLL
            for (int k = 0; k < 4; ++k)
                UNROLL
                for (int c = 0; c < 3; ++c)
                    MQ[k][c] = ((M[k][0] * Q[0][c][i] + M[k][1] * Q[1][c][i]) +
                                M[k][2] * Q[2][c][i]) +
                               M[k][3] * Q[3][c][i];
            UNROLL
            for (int c = 0; c < 3; ++c) {
                UNROLL
                for (int d = 0; d <= c; ++d)
                    H[c][d] = ((Q[0][c][i] * MQ[0][d] + Q[1][c][i] * MQ[1][d]) +
                               Q[2][c][i] * MQ[2][d]) +
                              Q[3][c][i] * MQ[3][d];
                g[c] = ((Q[0][c][i] * b[0][i] + Q[1][c][i] * b[1][i]) + Q[2][c][i] * b[2][i]) +
                       Q[3][c][i] * b[3][i];
            }
            double minus_g[3] = {-g[0], -g[1], -g[2]}, newton[3], damped[3];
            int64_t spd = solve_spd3(H[0][0], H[1][0], H[1][1], H[2][0], H[2][1], H[2][2],
                                     minus_g, newton);
            double promise = -0.5 * ((g[0] * newton[0] + g[1] * newton[1]) + g[2] * newton[2]);
            double length = sqrt((newton[0] * newton[0] + newton[1] * newton[1]) +
                                 newton[2] * newton[2]);
            double rounding = ROUNDING * EPS * noise[i];
            noise[i] = rounding;
            small[i] = spd & (length <= STEP_TOL);
            int64_t pol = spd & (promise <= POLISH_FTOL * s->cost[i] + rounding);
            polish[i] = pol;
            double floor = ((H[0][0] + H[1][1]) + H[2][2]) * 1e-12 / 3.0, mu = s->mu[i];
            int64_t ok = solve_spd3(H[0][0] + mu * (H[0][0] + floor), H[1][0],
                                    H[1][1] + mu * (H[1][1] + floor), H[2][0], H[2][1],
                                    H[2][2] + mu * (H[2][2] + floor), minus_g, damped);
            ok |= pol;
            solved[i] = ok;
            double t[4];
            UNROLL
            for (int k = 0; k < 4; ++k) {
                double step0 = pol ? newton[0] : damped[0];
                double step1 = pol ? newton[1] : damped[1];
                double step2 = pol ? newton[2] : damped[2];
                double move = (Q[k][0][i] * step0 + Q[k][1][i] * step1) + Q[k][2][i] * step2;
                t[k] = s->X[k][i] + (ok ? move : 0.0);
            }
            double inv = 1.0 / sqrt(((t[0] * t[0] + t[1] * t[1]) + t[2] * t[2]) + t[3] * t[3]);
            UNROLL
            for (int k = 0; k < 4; ++k)
                T[k][i] = t[k] * inv;
        }
        costs(P, V, &s->px, n, (const double (*)[CHUNK])T, tc);
        /* Accept or reject, row by row (vectorised). */
        int64_t any_stop = it == LM_MAX_ITER - 1;
        for (int i = 0; i < n; ++i) {
            double c = s->cost[i];
            int64_t accept = solved[i] & (polish[i] ? tc[i] <= c + noise[i] : tc[i] < c);
            UNROLL
            for (int k = 0; k < 4; ++k)
                s->X[k][i] = accept ? T[k][i] : s->X[k][i];
            s->cost[i] = accept ? tc[i] : c;
            double down = s->mu[i] * 0.3; /* fmax(down, 1e-12): mu is never NaN */
            double mu = accept ? (down > 1e-12 ? down : 1e-12) : s->mu[i] * 10.0;
            s->mu[i] = mu;
            s->polished[i] += (double)polish[i];
            int64_t done = (small[i] & (accept | polish[i])) | (s->polished[i] >= MAX_POLISH);
            finished[i] = done;
            stop[i] = done | (mu > MU_MAX);
            any_stop |= stop[i];
        }
        if (!any_stop)
            continue;
        /* The rows that stop leave the packed set, each hole filled by the last row still
         * going: a row's steps do not depend on its place, and with many views a row's pixels
         * are many cache lines to move. */
        int last = it == LM_MAX_ITER - 1, kept = n;
        for (int i = 0; i < kept; ++i) {
            if (!(stop[i] | last))
                continue;
            lm_leave(s, i, X_out, conv, cost_out, finished);
            while (kept - 1 > i && (stop[kept - 1] | last)) {
                --kept;
                lm_leave(s, kept, X_out, conv, cost_out, finished);
            }
            if (--kept > i) /* a row still going */
                lm_move(s, V, i, kept);
        }
        n = kept;
    }
}

/* The unit direction C4 X[:3] - X4 C[:3] from the centre c to the point X (homogeneous). */
ALWAYS_INLINE void ray_direction(const double *c, double X0, double X1, double X2, double X3,
                                 double d[3])
{
    double d0 = c[3] * X0 - X3 * c[0], d1 = c[3] * X1 - X3 * c[1];
    double d2 = c[3] * X2 - X3 * c[2];
    double inv = 1.0 / sqrt((d0 * d0 + d1 * d1) + d2 * d2);
    d[0] = d0 * inv;
    d[1] = d1 * inv;
    d[2] = d2 * inv;
}

/*
 * For each row that `want`s one, the pair of observing views whose rays to its DLT point meet
 * at the widest angle (_widest_pairs: the smallest |cos| of the angle between the directions
 * C4 X[:3] - X4 C[:3], the first such pair in order), or the first two observing views when no
 * pair has a finite angle; -1 for the other rows.
 */
ALWAYS_INLINE void widest_pairs(const double *C, int V, chunk_state *s, int m,
                                const int64_t *restrict want)
{
    double best[CHUNK];
    int64_t first[CHUNK], second[CHUNK];
    double (*restrict dir)[3][CHUNK] = s->dir; /* apart from the rest of s */
    for (int i = 0; i < m; ++i) {
        first[i] = second[i] = -1;
        best[i] = INFINITY;
    }
    for (int w = 0; w < V; ++w) {
        const double *c = C + 4 * w;
        for (int i = 0; i < m; ++i) {
            double d[3];
            ray_direction(c, s->dlt[0][i], s->dlt[1][i], s->dlt[2][i], s->dlt[3][i], d);
            dir[w][0][i] = d[0];
            dir[w][1][i] = d[1];
            dir[w][2][i] = d[2];
            int64_t seen = s->px.seen[w][i];
            int64_t is_second = seen & (first[i] >= 0) & (second[i] < 0);
            second[i] = is_second ? w : second[i];
            first[i] = seen & (first[i] < 0) ? w : first[i];
        }
    }
    for (int i = 0; i < m; ++i) {
        int64_t f = first[i], g = second[i];
        s->pair[i] = f * V - f * (f + 1) / 2 + (g - f - 1);
    }
    for (int wi = 0, k = 0; wi < V; ++wi)
        for (int wj = wi + 1; wj < V; ++wj, ++k)
            for (int i = 0; i < m; ++i) {
                double cos = fabs((dir[wi][0][i] * dir[wj][0][i] +
                                   dir[wi][1][i] * dir[wj][1][i]) +
                                  dir[wi][2][i] * dir[wj][2][i]);
                int64_t wider = s->px.seen[wi][i] & s->px.seen[wj][i] & FINITE(cos) &
                                (cos < best[i]);
                best[i] = wider ? cos : best[i];
                s->pair[i] = wider ? k : s->pair[i];
            }
    for (int i = 0; i < m; ++i)
        s->pair[i] = want[i] ? s->pair[i] : -1;
}

/*
 * For the m rows of s, each observing view's widest partner at the row's DLT point: the first
 * observing view whose ray meets its own at the smallest finite |cos| (_multiview.
 * _widest_partners), into s->partner[w][i]; -1 where there is none.
 */
static void widest_partners(const double *C, int V, chunk_state *s, int m)
{
    double (*restrict dir)[3][CHUNK] = s->dir;
    int16_t (*restrict partner)[CHUNK] = s->partner;
    for (int w = 0; w < V; ++w)
        for (int i = 0; i < m; ++i) {
            double d[3];
            ray_direction(C + 4 * w, s->dlt[0][i], s->dlt[1][i], s->dlt[2][i], s->dlt[3][i], d);
            dir[w][0][i] = d[0];
            dir[w][1][i] = d[1];
            dir[w][2][i] = d[2];
        }
    for (int w = 0; w < V; ++w) {
        double best[CHUNK];
        for (int i = 0; i < m; ++i) {
            best[i] = INFINITY;
            partner[w][i] = -1;
        }
        for (int v = 0; v < V; ++v) {
            if (v == w)
                continue;
            for (int i = 0; i < m; ++i) {
                double cos = fabs((dir[w][0][i] * dir[v][0][i] + dir[w][1][i] * dir[v][1][i]) +
                                  dir[w][2][i] * dir[v][2][i]);
                int64_t wider = s->px.seen[w][i] & s->px.seen[v][i] & FINITE(cos) &
                                (cos < best[i]);
                best[i] = wider ? cos : best[i];
                partner[w][i] = wider ? (int16_t)v : partner[w][i];
            }
        }
    }
}

/*
 * Leave the further start of row `row` from pair k to the caller (the Polynomial fast path did
 * not finish it): (row, k) into a->left; whether there was room.
 */
static int leave_start(const views_args *a, Py_ssize_t row, int k)
{
    if (a->left == NULL)
        return 0;
    Py_ssize_t slot = (Py_ssize_t)__atomic_fetch_add(a->left_n, 1, __ATOMIC_RELAXED);
    if (slot >= a->left_cap)
        return 0;
    a->left[2 * slot] = row;
    a->left[2 * slot + 1] = k;
    return 1;
}

/*
 * The Polynomial method on the pair (i0, j0) (pair k) for the chunk rows rows[0..count): each
 * finished row's point goes to dest (by chunk row). A row that the fast path does not finish
 * is left to numpy (certified cleared), or, for a further start (global: the rows' numbers in
 * the call), only that start is left to the caller (leave_start). rows keeps the finished
 * rows; returns their number.
 */
static int pair_polynomial(const views_args *a, chunk_state *s, int i0, int j0, int k, int *rows,
                           int count, double (*dest)[CHUNK], const Py_ssize_t *global)
{
    if (count == 0)
        return 0;
    double cols[4][CHUNK];
    uint8_t st[CHUNK];
    for (int q = 0; q < count; ++q) {
        int i = rows[q];
        cols[0][q] = s->px.u[i0][i];
        cols[1][q] = s->px.v[i0][i];
        cols[2][q] = s->px.u[j0][i];
        cols[3][q] = s->px.v[j0][i];
    }
    polynomial_chunk(a->F + 9 * k, a->E + 6 * k, a->E + 6 * k + 3, a->P + 12 * i0,
                     a->P + 12 * j0, cols[0], cols[1], cols[2], cols[3], count, s->X, st);
    int done = 0;
    for (int q = 0; q < count; ++q) {
        int i = rows[q];
        if (st[q] == ROW_FALLBACK) {
            if (global == NULL || !leave_start(a, global[i], k))
                s->certified[i] = 0; /* numpy solves the row */
        } else if (st[q] == ROW_DONE) {
            for (int c = 0; c < 4; ++c)
                dest[c][i] = s->X[c * CHUNK + q];
            rows[done++] = i;
        }
    }
    return done;
}

/*
 * The Polynomial method on each row's pair (rows with pair[i] >= 0), pair by pair in their
 * order, each pair's rows in theirs. Only the pairs the chunk's rows name are visited: a rig of
 * many cameras has far more pairs than a chunk has rows.
 */
static void pairs_chunk(const views_args *a, int m, chunk_state *s)
{
    const int V = a->V;
    int64_t named[CHUNK];
    int count = 0;
    for (int i = 0; i < m; ++i) { /* the pairs named, ascending (an insertion sort) */
        int64_t k = s->pair[i];
        int q = count;
        while (q > 0 && named[q - 1] > k)
            --q;
        if (k < 0 || (q > 0 && named[q - 1] == k))
            continue;
        memmove(named + q + 1, named + q, (size_t)(count - q) * sizeof named[0]);
        named[q] = k;
        ++count;
    }
    for (int q = 0; q < count; ++q) {
        int k = (int)named[q], rows[CHUNK], n = 0;
        if (!a->pair_ok[k])
            continue; /* shared centre: no two-view point (NaN), the DLT starts */
        Py_ssize_t i0, j0;
        pair_views(V, k, &i0, &j0);
        for (int i = 0; i < m; ++i)
            if (s->pair[i] == k)
                rows[n++] = i;
        pair_polynomial(a, s, (int)i0, (int)j0, k, rows, n, s->poly, NULL);
    }
}

/*
 * Levenberg-Marquardt for the rows rows[0..k) of the chunk from their starts (columns of
 * start, by chunk row, any scale): each row's unit end point goes to X_end (4 a row, by chunk
 * row), whether it converged to conv and its cost to cost; a start of infinite cost leaves
 * NaN, not converged, infinite cost. (ROW_LOOPS: lm_chunk is vectorised in each variant.)
 */
ROW_LOOPS void refine_rows(const double *P, int V, chunk_state *s, const int *rows, int k,
                           const double (*start)[CHUNK], double *X_end, int64_t *conv,
                           double *cost)
{
    lm_rows *lm = &s->lm;
    int n = 0;
    for (int q = 0; q < k; ++q) {
        int i = rows[q];
        conv[i] = 0;
        cost[i] = INFINITY;
        for (int c = 0; c < 4; ++c) {
            X_end[4 * i + c] = NAN;
            lm->X[c][n] = start[c][i];
        }
        lm->mu[n] = MU_START;
        lm->polished[n] = 0.0;
        lm->row[n] = i;
        copy_pixel_row(&lm->px, n, &s->px, i, V);
        ++n;
    }
    for (int i = 0; i < n; ++i) { /* the unit starts */
        double x0 = lm->X[0][i], x1 = lm->X[1][i], x2 = lm->X[2][i], x3 = lm->X[3][i];
        double inv = 1.0 / sqrt(((x0 * x0 + x1 * x1) + x2 * x2) + x3 * x3);
        lm->X[0][i] = x0 * inv;
        lm->X[1][i] = x1 * inv;
        lm->X[2][i] = x2 * inv;
        lm->X[3][i] = x3 * inv;
    }
    costs(P, V, &lm->px, n, (const double (*)[CHUNK])lm->X, lm->cost);
    int kept = 0;
    for (int i = 0; i < n; ++i) /* a start of infinite cost stays NaN, not converged */
        if (lm->cost[i] < INFINITY) {
            if (kept != i)
                lm_move(lm, V, kept, i);
            ++kept;
        }
    lm_chunk(P, V, lm, kept, X_end, conv, cost);
}

/* Keep, for the rows rows[0..k), the further start's end point where its cost is lower (into
 * row global[i] of X). */
static void keep_lower(chunk_state *s, const int *rows, int k, const Py_ssize_t *global,
                       double *X)
{
    for (int q = 0; q < k; ++q) {
        int i = rows[q];
        if (s->try_cost[i] < s->c_end[i]) {
            for (int c = 0; c < 4; ++c)
                X[4 * global[i] + c] = s->try_X[4 * i + c];
            s->c_end[i] = s->try_cost[i];
            s->conv[i] = s->try_conv[i];
        }
    }
}

/*
 * _multiview._multi_start for the m rows of s (all of them have a minimum that costs more than
 * MULTI_START_COST square pixels per observing view: an outlier among their observations,
 * where the cost can have several local minima): refined again from the DLT and from the
 * Polynomial point of every pair of views that observed them (of each observing view and its
 * widest partner, for a row seen by more than MULTI_START_ALL_PAIRS views), in that order; a
 * lower cost replaces the row's point (row global[i] of a->X). A start that the Polynomial fast
 * path does not finish is left to the caller (leave_start), or, without room, the row to numpy
 * (certified cleared).
 */
static void multi_start(const views_args *a, chunk_state *s, int m, const Py_ssize_t *global)
{
    const int V = a->V;
    int rows[CHUNK], k = m;
    for (int i = 0; i < m; ++i)
        rows[i] = i;
    /* A start that the row's first refinement had already (the DLT, or its pair's Polynomial
     * point, the same bits) would end where that one did: it is skipped. */
    int sub[CHUNK] = {0}, count2 = 0;
    for (int q = 0; q < k; ++q)
        if (s->from_poly[rows[q]])
            sub[count2++] = rows[q];
    refine_rows(a->P, V, s, sub, count2, (const double (*)[CHUNK])s->dlt, s->try_X,
                s->try_conv, s->try_cost);
    keep_lower(s, sub, count2, global, a->X);
    int64_t views[CHUNK], every[CHUNK], all_every = 1;
    for (int i = 0; i < m; ++i)
        views[i] = 0;
    for (int w = 0; w < V; ++w)
        for (int i = 0; i < m; ++i)
            views[i] += s->px.seen[w][i];
    for (int i = 0; i < m; ++i) {
        every[i] = views[i] <= MULTI_START_ALL_PAIRS;
        all_every &= every[i];
    }
    if (!all_every)
        widest_partners(a->C, V, s, m);
    for (int i0 = 0; i0 < V; ++i0)
        for (int j0 = i0 + 1; j0 < V; ++j0) {
            int pk = pair_index(V, i0, j0);
            if (!a->pair_ok[pk])
                continue; /* shared centre: no two-view point (NaN, infinite cost) */
            count2 = 0;
            for (int q = 0; q < k; ++q) {
                int i = rows[q];
                int64_t had = s->from_poly[i] & (s->pair[i] == pk);
                int chosen = every[i] || s->partner[i0][i] == j0 || s->partner[j0][i] == i0;
                if (s->px.seen[i0][i] & s->px.seen[j0][i] & !had & chosen)
                    sub[count2++] = i;
            }
            int done = pair_polynomial(a, s, i0, j0, pk, sub, count2, s->start, global);
            refine_rows(a->P, V, s, sub, done, (const double (*)[CHUNK])s->start, s->try_X,
                        s->try_conv, s->try_cost);
            keep_lower(s, sub, done, global, a->X);
        }
}

/* The rows of a range that the multi-start takes, gathered from its chunks (queue_outliers). */
typedef struct {
    chunk_state s;
    Py_ssize_t global[CHUNK];
    int n;
} outlier_rows;

/* The multi-start for the gathered rows, and their status. */
static void flush_outliers(const views_args *a, outlier_rows *o)
{
    if (o->n == 0)
        return;
    multi_start(a, &o->s, o->n, o->global);
    for (int q = 0; q < o->n; ++q)
        a->status[o->global[q]] = !o->s.certified[q] ? VIEW_FALLBACK
                                  : o->s.conv[q]     ? VIEW_DONE
                                                     : VIEW_NOT_CONVERGED;
    o->n = 0;
}

/*
 * Gather the rows of a chunk (its first row is row `first` of the frame) whose minimum costs
 * more than MULTI_START_COST square pixels per observing view, and run the multi-start once
 * CHUNK rows are gathered: a chunk holds few of them, and its rows side by side run as
 * vectors only when there are enough.
 */
static void queue_outliers(const views_args *a, const chunk_state *s, int m,
                           const int64_t *count, Py_ssize_t first, outlier_rows *o)
{
    const int V = a->V;
    for (int i = 0; i < m; ++i) {
        if (!(s->enough[i] && s->certified[i] &&
              !(s->c_end[i] <= MULTI_START_COST * (double)count[i])))
            continue;
        chunk_state *t = &o->s;
        int q = o->n;
        copy_pixel_row(&t->px, q, &s->px, i, V);
        for (int c = 0; c < 4; ++c)
            t->dlt[c][q] = s->dlt[c][i];
        t->pair[q] = s->pair[i];
        t->from_poly[q] = s->from_poly[i];
        t->c_end[q] = s->c_end[i];
        t->conv[q] = s->conv[i];
        t->certified[q] = 1;
        o->global[q] = first + i;
        if (++o->n == CHUNK)
            flush_outliers(a, o);
    }
}

/*
 * The m rows of a chunk from `start`: their pixels by columns, the DLT, and for the optimal
 * method the pair's Polynomial point, the better start and Levenberg-Marquardt; X and status
 * written for every row.
 */
ROW_LOOPS static void views_chunk(const views_args *a, Py_ssize_t start, int m, chunk_state *s,
                                  outlier_rows *o)
{
    const int V = a->V;
    const double *P = a->P;
    int64_t count[CHUNK], corrupt[CHUNK];
    load_pixels(a->xs, a->n, V, start, m, a->max_pixel, &s->px, count, corrupt);
    /* The DLT, and the widest pair of each row. */
    for (int i = 0; i < m; ++i)
        s->enough[i] = (count[i] >= 2) & !corrupt[i];
    if (a->dlt == NULL) {
        dlt_chunk(P, V, &s->px, m, s->enough, s->dlt, s->certified, &s->dlt_left);
    } else { /* given (an SVD's, for the rows whose DLT the certificate did not accept) */
        const double *d = a->dlt + 4 * start;
        for (int i = 0; i < m; ++i) {
            int64_t finite = 1;
            for (int c = 0; c < 4; ++c) {
                s->dlt[c][i] = d[4 * i + c];
                finite &= FINITE(d[4 * i + c]);
            }
            s->certified[i] = s->enough[i] & finite;
        }
    }
    for (int i = 0; i < m; ++i)
        for (int k = 0; k < 4; ++k)
            s->poly[k][i] = NAN;
    if (a->optimal && V > 2)
        widest_pairs(a->C, V, s, m, s->certified);
    uint8_t *status = a->status + start;
    double *out = a->X + 4 * start;
    if (!a->optimal || V == 2) {
        for (int i = 0; i < m; ++i) {
            status[i] = !s->enough[i] ? VIEW_UNUSABLE : s->certified[i] ? VIEW_DONE : VIEW_FALLBACK;
            for (int k = 0; k < 4; ++k)
                out[4 * i + k] = s->dlt[k][i];
        }
        return;
    }
    pairs_chunk(a, m, s);
    /* The better start of each row. */
    costs(P, V, &s->px, m, (const double (*)[CHUNK])s->dlt, s->c_dlt);
    costs(P, V, &s->px, m, (const double (*)[CHUNK])s->poly, s->c_poly);
    int rows[CHUNK], k = 0;
    for (int i = 0; i < m; ++i) {
        s->conv[i] = 0;
        s->c_end[i] = INFINITY;
        for (int c = 0; c < 4; ++c)
            out[4 * i + c] = NAN;
        if (!s->enough[i] || !s->certified[i])
            continue;
        int64_t from_poly = s->c_poly[i] < s->c_dlt[i];
        s->from_poly[i] = from_poly;
        for (int c = 0; c < 4; ++c)
            s->start[c][i] = from_poly ? s->poly[c][i] : s->dlt[c][i];
        rows[k++] = i;
    }
    refine_rows(P, V, s, rows, k, (const double (*)[CHUNK])s->start, out, s->conv, s->c_end);
    for (int i = 0; i < m; ++i)
        status[i] = !s->enough[i]      ? VIEW_UNUSABLE
                    : !s->certified[i] ? VIEW_FALLBACK
                    : s->conv[i]       ? VIEW_DONE
                                       : VIEW_NOT_CONVERGED;
    queue_outliers(a, s, m, count, start, o); /* their status again after the multi-start */
}

static void views_range(void *ctx, Py_ssize_t lo, Py_ssize_t hi)
{
    const views_args *a = ctx;
    struct range_state {
        chunk_state s;
        outlier_rows o;
    } *w;
    size_t head = line_round(sizeof *w), columns = state_bytes(a->V);
    char *block = aligned_alloc(64, head + 2 * columns);
    if (block == NULL) { /* no memory: numpy solves every row */
        for (Py_ssize_t i = lo; i < hi; ++i)
            a->status[i] = VIEW_FALLBACK;
        return;
    }
    w = (struct range_state *)block;
    state_place(&w->s, a->V, block + head);
    state_place(&w->o.s, a->V, block + head + columns);
    w->o.n = 0;
    for (Py_ssize_t start = lo; start < hi; start += CHUNK)
        views_chunk(a, start, (int)(hi - start < CHUNK ? hi - start : CHUNK), &w->s, &w->o);
    flush_outliers(a, &w->o);
    free(w);
}

/*
 * views(P, C, xs, F, E, pair_ok, optimal, max_pixel, X, status[, threads[, dlt[, left,
 * left_n]]]): P (V, 3, 4) cameras, C (V, 4) unit centres, xs (V, N, 2) pixels (non-finite: not
 * observed), F (K, 3, 3) and E (K, 2, 3) the prepared fundamental matrices and conditioned
 * epipoles of the K pairs (i < j, in order), pair_ok (K uint8) whether each pair's centres are
 * distinct; X (N, 4) and status (N uint8) receive each row's point and VIEW_* status. dlt (N, 4)
 * or None: the rows' DLT points. left (L, 2) int64 receives (row, pair) of each further start
 * of the multi-start that the Polynomial fast path did not finish, left_n (1 int64) their
 * number (beyond L: not written, their rows VIEW_FALLBACK).
 */
PyObject *py_views(PyObject *self, PyObject *args)
{
    (void)self;
    Py_buffer P, C, xs, F, E, ok, X, status, dlt = {0}, left = {0}, left_n = {0};
    int optimal, threads = 1;
    double max_pixel;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*idw*w*|iz*w*w*", &P, &C, &xs, &F, &E, &ok,
                          &optimal, &max_pixel, &X, &status, &threads, &dlt, &left, &left_n))
        return NULL;
    Py_buffer *all[] = {&P, &C, &xs, &F, &E, &ok, &X, &status, &dlt, &left, &left_n};
    PyObject *result = NULL;
    Py_ssize_t V = P.len / 96, n = status.len, K = V * (V - 1) / 2;
    if (V < 2 || V > VIEWS_MAX || P.len != 96 * V) {
        PyErr_Format(PyExc_ValueError, "views: P must hold 2 to %d cameras (3, 4) float64",
                     VIEWS_MAX);
    } else if (check_len(&C, 4 * V, 8, "C") && check_len(&xs, 2 * V * n, 8, "xs") &&
               check_len(&F, 9 * K, 8, "F") && check_len(&E, 6 * K, 8, "E") &&
               check_len(&ok, K, 1, "pair_ok") && check_len(&X, 4 * n, 8, "X") &&
               (dlt.buf == NULL || check_len(&dlt, 4 * n, 8, "dlt")) &&
               (left.buf == NULL || check_len(&left_n, 1, 8, "left_n"))) {
        views_args a = {(int)V,  optimal != 0, n,         max_pixel, P.buf,    C.buf,
                        xs.buf,  F.buf,        E.buf,     ok.buf,    dlt.buf,  X.buf,
                        status.buf, left.buf, left.len / 16, left_n.buf};
        if (a.left != NULL)
            *a.left_n = 0;
        Py_BEGIN_ALLOW_THREADS
        parallel_blocks(views_range, &a, n, threads);
        Py_END_ALLOW_THREADS
        result = Py_None;
        Py_INCREF(result);
    }
    release_all(all, sizeof all / sizeof all[0]);
    return result;
}
