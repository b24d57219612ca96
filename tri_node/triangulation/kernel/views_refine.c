/*
 * refine(): the Levenberg-Marquardt of views() (multiview.c, refine_rows) from given starts,
 * _multiview.refine row by row, CHUNK rows at a time.
 */
#include "kernel.h"

typedef struct {
    int V;
    Py_ssize_t n;
    const double *P, *xs, *X0; /* (V, 3, 4), (V, N, 2) (non-finite: not observed), (N, 4) */
    double *X, *cost;          /* (N, 4), (N,) out */
    uint8_t *conv;             /* (N,) out */
    int no_memory;
} refine_args;

static void refine_range(void *ctx, Py_ssize_t lo, Py_ssize_t hi)
{
    refine_args *a = ctx;
    size_t head = line_round(sizeof(chunk_state));
    chunk_state *s = aligned_alloc(64, head + state_bytes(a->V));
    if (s == NULL) {
        __atomic_store_n(&a->no_memory, 1, __ATOMIC_RELAXED);
        return;
    }
    state_place(s, a->V, (char *)s + head);
    for (Py_ssize_t first = lo; first < hi; first += CHUNK) {
        int m = (int)(hi - first < CHUNK ? hi - first : CHUNK), rows[CHUNK];
        int64_t conv[CHUNK], count[CHUNK], corrupt[CHUNK];
        load_pixels(a->xs, a->n, a->V, first, m, INFINITY, &s->px, count, corrupt);
        for (int i = 0; i < m; ++i) {
            rows[i] = i;
            for (int c = 0; c < 4; ++c)
                s->start[c][i] = a->X0[4 * (first + i) + c];
        }
        double *X = a->X + 4 * first, *cost = a->cost + first;
        refine_rows(a->P, a->V, s, rows, m, (const double (*)[CHUNK])s->start, X, conv, cost);
        for (int i = 0; i < m; ++i) {
            a->conv[first + i] = (uint8_t)conv[i];
            if (cost[i] < INFINITY)
                continue;
            /* A start of infinite cost is returned as it came, unit (refine's contract). */
            const double *x0 = s->start[0] + i;
            double t[4] = {x0[0], x0[CHUNK], x0[2 * CHUNK], x0[3 * CHUNK]};
            double inv = 1.0 / sqrt(((t[0] * t[0] + t[1] * t[1]) + t[2] * t[2]) + t[3] * t[3]);
            for (int c = 0; c < 4; ++c)
                X[4 * i + c] = t[c] * inv;
        }
    }
    free(s);
}

/*
 * refine(P, xs, X0, X, converged, cost[, threads]): _multiview.refine for the N rows of xs
 * (V, N, 2), non-finite pixels marking views that did not observe a row, from the starts X0
 * (N, 4): the unit end points into X (N, 4), whether each converged (N uint8) and its cost
 * (N float64, inf where the start's cost is not finite).
 */
PyObject *py_refine(PyObject *self, PyObject *args)
{
    (void)self;
    Py_buffer P, xs, X0, X, conv, cost;
    int threads = 1;
    if (!PyArg_ParseTuple(args, "y*y*y*w*w*w*|i", &P, &xs, &X0, &X, &conv, &cost, &threads))
        return NULL;
    Py_buffer *all[] = {&P, &xs, &X0, &X, &conv, &cost};
    PyObject *result = NULL;
    Py_ssize_t V = P.len / 96, n = conv.len;
    if (V < 2 || V > VIEWS_MAX || P.len != 96 * V) {
        PyErr_Format(PyExc_ValueError, "refine: P must hold 2 to %d cameras (3, 4) float64",
                     VIEWS_MAX);
    } else if (check_len(&xs, 2 * V * n, 8, "xs") && check_len(&X0, 4 * n, 8, "X0") &&
               check_len(&X, 4 * n, 8, "X") && check_len(&cost, n, 8, "cost")) {
        refine_args a = {(int)V, n, P.buf, xs.buf, X0.buf, X.buf, cost.buf, conv.buf, 0};
        Py_BEGIN_ALLOW_THREADS
        parallel_blocks(refine_range, &a, n, threads);
        Py_END_ALLOW_THREADS
        if (a.no_memory) {
            PyErr_NoMemory();
        } else {
            result = Py_None;
            Py_INCREF(result);
        }
    }
    release_all(all, sizeof all / sizeof all[0]);
    return result;
}
