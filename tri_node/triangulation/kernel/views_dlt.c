/*
 * The DLT of views() (multiview.c): _linear.py's certified null vector of eq. 8 over the
 * observing views (linear_eigen_views), row by row, the rows of a chunk side by side.
 */
#include "kernel.h"

/* The constants of _linear.py. */
#define NEWTON_STEP_TOL 1e-9
#define CERTIFY_TOL 2e-11
#define POWER_STEPS 2
#define EXTRA_NEWTON_STEPS 4

/* Complete unrolling of the small loops inside row loops, so that the row loops vectorise. */
#define UNROLL _Pragma("GCC unroll 16")

/* The columns other than j, ascending. */
static const int OTHERS[4][3] = {{1, 2, 3}, {0, 2, 3}, {0, 1, 3}, {0, 1, 2}};

/* The adjugate G of a symmetric 4x4 matrix S (itself symmetric), from its 2x2 minors. */
ALWAYS_INLINE void adjugate_sym(const double S[4][4], double G[4][4])
{
    double top[4][4], bottom[4][4];
    UNROLL
    for (int j = 0; j < 4; ++j)
        UNROLL
        for (int k = j + 1; k < 4; ++k) {
            top[j][k] = S[0][j] * S[1][k] - S[0][k] * S[1][j];
            bottom[j][k] = S[2][j] * S[3][k] - S[2][k] * S[3][j];
        }
    UNROLL
    for (int i = 0; i < 4; ++i) {
        /* The minor without row i, expanded along the row it keeps from the other half. */
        const double *o = i < 2 ? S[1 - i] : S[5 - i];
        double (*mn)[4] = i < 2 ? bottom : top;
        UNROLL
        for (int j = 0; j < 4; ++j) {
            const int c0 = OTHERS[j][0], c1 = OTHERS[j][1], c2 = OTHERS[j][2];
            double minor = (o[c0] * mn[c1][c2] - o[c1] * mn[c0][c2]) + o[c2] * mn[c0][c1];
            G[j][i] = ((i + j) & 1) ? -minor : minor; /* adj = cofactors transposed */
        }
    }
}

/*
 * One Newton step for the Rayleigh quotient |A x|^2 on the unit sphere (_linear._newton_step)
 * from g = A^T (A x) and theta = |A x|^2, both computed from the rows of A: x moves to its new
 * unit value; returns whether the certificate of _linear._accept holds.
 */
ALWAYS_INLINE int64_t newton_step(const double S[4][4], double alpha, const double g[4],
                                  double theta, double x[4])
{
    double half_beta = theta + 0.5 * alpha, h[4], M[4][4];
    UNROLL
    for (int i = 0; i < 4; ++i)
        h[i] = half_beta * x[i] - g[i];
    UNROLL
    for (int i = 0; i < 4; ++i)
        UNROLL
        for (int j = i; j < 4; ++j) {
            double entry = (S[i][j] + x[i] * h[j]) + h[i] * x[j];
            M[i][j] = M[j][i] = i == j ? entry - theta : entry;
        }
    /* LDL^T. */
    double L[4][4], d[4], inv_d[4];
    UNROLL
    for (int j = 0; j < 4; ++j) {
        double dj = M[j][j];
        UNROLL
        for (int k = 0; k < j; ++k)
            dj -= L[j][k] * L[j][k] * d[k];
        d[j] = dj;
        inv_d[j] = 1.0 / dj;
        UNROLL
        for (int i = j + 1; i < 4; ++i) {
            double t = M[j][i];
            UNROLL
            for (int k = 0; k < j; ++k)
                t -= L[i][k] * L[j][k] * d[k];
            L[i][j] = t * inv_d[j];
        }
    }
    double y[4], z[4];
    UNROLL
    for (int i = 0; i < 4; ++i) {
        double t = theta * x[i] - g[i];
        UNROLL
        for (int k = 0; k < i; ++k)
            t -= L[i][k] * y[k];
        y[i] = t;
    }
    UNROLL
    for (int i = 3; i >= 0; --i) {
        double t = y[i] * inv_d[i];
        UNROLL
        for (int k = i + 1; k < 4; ++k)
            t -= L[k][i] * z[k];
        z[i] = t;
    }
    /* trace(M^-1) = sum_k |row k of L^-1|^2 / d_k. */
    double W[4][4], trace = inv_d[0];
    UNROLL
    for (int i = 1; i < 4; ++i) {
        double row_sq = 1.0;
        UNROLL
        for (int j = 0; j < i; ++j) {
            double w = -L[i][j];
            UNROLL
            for (int k = j + 1; k < i; ++k)
                w -= L[i][k] * W[k][j];
            W[i][j] = w;
            row_sq += w * w;
        }
        trace += row_sq * inv_d[i];
    }
    int64_t pd = (d[0] > 0) & (d[1] > 0) & (d[2] > 0) & (d[3] > 0);
    double gap = pd ? 1.0 / trace : 0.0;
    double step = sqrt(((z[0] * z[0] + z[1] * z[1]) + z[2] * z[2]) + z[3] * z[3]);
    double t[4] = {x[0] + z[0], x[1] + z[1], x[2] + z[2], x[3] + z[3]};
    double inv = 1.0 / sqrt(((t[0] * t[0] + t[1] * t[1]) + t[2] * t[2]) + t[3] * t[3]);
    UNROLL
    for (int i = 0; i < 4; ++i)
        x[i] = t[i] * inv;
    double sigma_sum = sqrt(gap + theta) + sqrt(theta);
    double bound = EPS * sqrt(alpha) * sigma_sum / gap;
    return pd & (step <= NEWTON_STEP_TOL) & (bound <= CERTIFY_TOL);
}

/* The ten entries of a symmetric 4x4 matrix, row by row from the diagonal. */
static const int SYM[4][4] = {{0, 1, 2, 3}, {1, 4, 5, 6}, {2, 5, 7, 8}, {3, 6, 8, 9}};

/* The two rows of eq. 8 of view w (camera p) for row i of px: u p3 - p1 and v p3 - p2 (0 where
 * the view did not observe the row). */
ALWAYS_INLINE void equations(const double *p, const chunk_pixels *px, int w, int i,
                             double au[4], double av[4])
{
    int64_t seen = px->seen[w][i];
    UNROLL
    for (int j = 0; j < 4; ++j) {
        au[j] = seen ? px->u[w][i] * p[8 + j] - p[j] : 0.0;
        av[j] = seen ? px->v[w][i] * p[8 + j] - p[4 + j] : 0.0;
    }
}

/*
 * One Newton step on each of the m rows of px that is not yet certified (the others keep X):
 * g = A^T (A x) and theta = |A x|^2 from the rows of A, then newton_step; returns how many
 * rows are still uncertified.
 */
ALWAYS_INLINE int newton_pass(const double *P, int V, const chunk_pixels *px, int m,
                              const double (*S)[CHUNK], const double *alpha, double (*X)[CHUNK],
                              int64_t *restrict certified)
{
    double g[4][CHUNK], theta[CHUNK];
    for (int i = 0; i < m; ++i) {
        UNROLL
        for (int k = 0; k < 4; ++k)
            g[k][i] = 0.0;
        theta[i] = 0.0;
    }
    for (int w = 0; w < V; ++w) {
        const double *p = P + 12 * w;
        for (int i = 0; i < m; ++i) {
            double au[4], av[4];
            equations(p, px, w, i, au, av);
            double ru = ((au[0] * X[0][i] + au[1] * X[1][i]) + au[2] * X[2][i]) + au[3] * X[3][i];
            double rv = ((av[0] * X[0][i] + av[1] * X[1][i]) + av[2] * X[2][i]) + av[3] * X[3][i];
            UNROLL
            for (int k = 0; k < 4; ++k)
                g[k][i] += au[k] * ru + av[k] * rv;
            theta[i] += ru * ru + rv * rv;
        }
    }
    int64_t left = 0;
    for (int i = 0; i < m; ++i) {
        double Si[4][4], x[4] = {X[0][i], X[1][i], X[2][i], X[3][i]};
        double gi[4] = {g[0][i], g[1][i], g[2][i], g[3][i]};
        UNROLL
        for (int j = 0; j < 4; ++j)
            UNROLL
            for (int k = 0; k < 4; ++k)
                Si[j][k] = S[SYM[j][k]][i];
        int64_t was = certified[i];
        int64_t ok = newton_step(Si, alpha[i], gi, theta[i], x);
        UNROLL
        for (int k = 0; k < 4; ++k)
            X[k][i] = was ? X[k][i] : x[k];
        certified[i] = was | ok;
        left += !(was | ok);
    }
    return (int)left;
}

/*
 * The DLT (eq. 8 over the observing views) of the m rows of px, side by side: the unit null
 * vector with X[3] >= 0 into X, and whether the Newton certificate of _linear._null_vectors
 * accepted it (after at most 1 + EXTRA_NEWTON_STEPS steps) into certified. The start is
 * _linear._start_vector's: adj(A) adj(A)^T is adj(A^T A), here formed from S = A^T A.
 */
ROW_LOOPS void dlt_chunk(const double *P, int V, const chunk_pixels *px, int m,
                             const int64_t *restrict enough, double (*X)[CHUNK],
                             int64_t *restrict certified, dlt_rows *left)
{
    double S[10][CHUNK], alpha[CHUNK];
    for (int i = 0; i < m; ++i)
        UNROLL
        for (int k = 0; k < 10; ++k)
            S[k][i] = 0.0;
    for (int w = 0; w < V; ++w) {
        const double *p = P + 12 * w;
        for (int i = 0; i < m; ++i) {
            double au[4], av[4];
            equations(p, px, w, i, au, av);
            UNROLL
            for (int j = 0; j < 4; ++j)
                UNROLL
                for (int k = j; k < 4; ++k)
                    S[SYM[j][k]][i] += au[j] * au[k] + av[j] * av[k];
        }
    }
    for (int i = 0; i < m; ++i) {
        double Si[4][4], G[4][4];
        UNROLL
        for (int j = 0; j < 4; ++j)
            UNROLL
            for (int k = 0; k < 4; ++k)
                Si[j][k] = S[SYM[j][k]][i];
        alpha[i] = ((Si[0][0] + Si[1][1]) + Si[2][2]) + Si[3][3];
        adjugate_sym(Si, G);
        /* The column of the largest diagonal entry, then POWER_STEPS power steps. */
        double x[4] = {G[0][0], G[1][0], G[2][0], G[3][0]}, top = G[0][0];
        UNROLL
        for (int j = 1; j < 4; ++j) {
            int64_t more = G[j][j] > top;
            top = more ? G[j][j] : top;
            UNROLL
            for (int k = 0; k < 4; ++k)
                x[k] = more ? G[k][j] : x[k];
        }
        UNROLL
        for (int s = 0; s <= POWER_STEPS; ++s) {
            double inv = 1.0 / sqrt(((x[0] * x[0] + x[1] * x[1]) + x[2] * x[2]) + x[3] * x[3]);
            double y[4];
            UNROLL
            for (int k = 0; k < 4; ++k)
                y[k] = x[k] * inv;
            UNROLL
            for (int k = 0; k < 4; ++k)
                x[k] = s == POWER_STEPS
                           ? y[k]
                           : ((G[k][0] * y[0] + G[k][1] * y[1]) + G[k][2] * y[2]) + G[k][3] * y[3];
        }
        UNROLL
        for (int k = 0; k < 4; ++k)
            X[k][i] = x[k];
        certified[i] = !enough[i]; /* rows without a DLT take no Newton steps */
    }
    /* The first Newton step on every row, the further ones on the rows still uncertified,
     * packed: a chunk of certified rows does not repeat whole passes for a few. */
    if (newton_pass(P, V, px, m, (const double (*)[CHUNK])S, alpha, X, certified)) {
        dlt_rows *r = left;
        int n = 0;
        for (int i = 0; i < m; ++i) {
            if (certified[i])
                continue;
            UNROLL
            for (int k = 0; k < 10; ++k)
                r->S[k][n] = S[k][i];
            UNROLL
            for (int k = 0; k < 4; ++k)
                r->X[k][n] = X[k][i];
            r->alpha[n] = alpha[i];
            r->certified[n] = 0;
            copy_pixel_row(&r->px, n, px, i, V);
            r->row[n++] = i;
        }
        for (int pass = 0; pass < EXTRA_NEWTON_STEPS; ++pass)
            if (!newton_pass(P, V, &r->px, n, (const double (*)[CHUNK])r->S, r->alpha, r->X,
                             r->certified))
                break;
        for (int q = 0; q < n; ++q) {
            int i = r->row[q];
            UNROLL
            for (int k = 0; k < 4; ++k)
                X[k][i] = r->X[k][q];
            certified[i] = r->certified[q];
        }
    }
    for (int i = 0; i < m; ++i) {
        double sign = X[3][i] < 0 ? -1.0 : 1.0;
        UNROLL
        for (int k = 0; k < 4; ++k)
            X[k][i] = enough[i] ? X[k][i] * sign : NAN;
        certified[i] &= enough[i];
    }
}
