/*
 * Selection without sorting: the k-th smallest value and np.median of float64 values, used for
 * the sample median of a frame's reprojection errors (sample_median(), records()) and for the
 * Hartley normalisation of a batch of pixels (normalising(), frames(); image_frames() for every
 * view of an N-view rig).
 */
#include "kernel.h"

/* ---- Selection -------------------------------------------------------------------------- */

/* The median of a, b and c (no NaN). */
static double median3(double a, double b, double c)
{
    double lo = a < b ? a : b, hi = a < b ? b : a;
    return c < lo ? lo : (c > hi ? hi : c);
}

/*
 * Move the values of a[lo..hi] that satisfy `x < p` (strict) or `x <= p` (!strict) to the
 * front of the range; return the index after them. Branch-free (the swap is unconditional), so
 * fresh data cost no mispredicted branches.
 */
static Py_ssize_t partition_front(double *a, Py_ssize_t lo, Py_ssize_t hi, double p, int strict)
{
    Py_ssize_t s = lo;
    if (strict)
        for (Py_ssize_t i = lo; i <= hi; ++i) {
            double x = a[i];
            a[i] = a[s];
            a[s] = x;
            s += x < p;
        }
    else
        for (Py_ssize_t i = lo; i <= hi; ++i) {
            double x = a[i];
            a[i] = a[s];
            a[s] = x;
            s += x <= p;
        }
    return s;
}

/*
 * The k-th smallest of a[0..n) (no NaN; the array is reordered so that a[0..k) <= a[k]).
 * Quickselect with a median-of-three pivot; when the pivot is the range's least value, a
 * three-way split (values below, equal to and above it), so runs of equal values (all-zero
 * errors) take linear time; small ranges are finished by insertion sort.
 */
static double select_kth(double *a, Py_ssize_t n, Py_ssize_t k)
{
    Py_ssize_t lo = 0, hi = n - 1;
    while (hi - lo > 16) {
        double p = median3(a[lo], a[lo + (hi - lo) / 2], a[hi]);
        Py_ssize_t below = partition_front(a, lo, hi, p, 1); /* [lo, below) < p */
        if (k < below) {
            hi = below - 1;
            continue;
        }
        if (below > lo) { /* the range shrinks without setting the values equal to p apart */
            lo = below;
            continue;
        }
        /* p is the range's least value: set its copies apart so that the range shrinks. */
        Py_ssize_t equal = partition_front(a, below, hi, p, 0); /* [below, equal) == p */
        if (k < equal)
            return a[k]; /* == p (a zero keeps the sign it has in a) */
        lo = equal; /* p itself is in [below, equal): the range shrinks */
    }
    for (Py_ssize_t i = lo + 1; i <= hi; ++i) {
        double x = a[i];
        Py_ssize_t j = i;
        for (; j > lo && a[j - 1] > x; --j)
            a[j] = a[j - 1];
        a[j] = x;
    }
    return a[k];
}

/* np.median of n > 0 finite values (reorders a): the middle one, or the mean of the two. */
static double median(double *a, Py_ssize_t n)
{
    double upper = select_kth(a, n, n / 2);
    if (n % 2)
        return upper;
    /* The largest of the lower half is the other middle value. */
    double lower = a[0];
    for (Py_ssize_t i = 1; i < n / 2; ++i)
        lower = a[i] > lower ? a[i] : lower;
    return (lower + upper) / 2.0;
}

/*
 * sample_median(values, max_sample) -> float: np.median of values[::step], step = ceil(n /
 * max_sample) when n > max_sample (else every value), NaN if that sample is empty or holds a
 * NaN: tri_node.pipeline's median of a frame's reprojection errors (non-negative values, so
 * the sign of a zero never matters). values: contiguous float64.
 */
double sample_median_of(const double *values, Py_ssize_t n, Py_ssize_t max_sample,
                        int *no_memory)
{
    if (n == 0)
        return NAN;
    Py_ssize_t step = n > max_sample ? (n + max_sample - 1) / max_sample : 1;
    Py_ssize_t m = (n + step - 1) / step;
    double *sample = malloc((size_t)m * sizeof(double)); /* no GIL needed (pool threads) */
    if (sample == NULL) {
        *no_memory = 1;
        return NAN;
    }
    int nan = 0;
    for (Py_ssize_t i = 0, j = 0; i < n; i += step, ++j) {
        sample[j] = values[i];
        nan |= values[i] != values[i];
    }
    double answer = nan ? NAN : median(sample, m);
    free(sample);
    return answer;
}

PyObject *py_sample_median(PyObject *self, PyObject *args)
{
    (void)self;
    Py_buffer v;
    Py_ssize_t max_sample;
    if (!PyArg_ParseTuple(args, "y*n", &v, &max_sample))
        return NULL;
    PyObject *result = NULL;
    if (v.len % 8 != 0 || max_sample < 1) {
        PyErr_SetString(PyExc_ValueError, "sample_median: float64 values and max_sample >= 1");
        goto done;
    }
    int no_memory = 0;
    double answer = sample_median_of(v.buf, v.len / 8, max_sample, &no_memory);
    result = no_memory ? PyErr_NoMemory() : PyFloat_FromDouble(answer);
done:
    PyBuffer_Release(&v);
    return result;
}

/* ---- Hartley normalisation (_polynomial._normalising, _quantised) ----------------------- */

/* Check that a buffer is a 1-D float64 or float32 vector (any stride, aligned or not). */
static int is_float_vector(const Py_buffer *b)
{
    return b->ndim == 1 && native_float(b);
}

/* Element i of such a vector, as a double (a float32 widens exactly). */
static double vector_at(const Py_buffer *b, Py_ssize_t i)
{
    const char *p = (const char *)b->buf + i * b->strides[0];
    if (b->itemsize == 4) {
        float f;
        memcpy(&f, p, sizeof f);
        return f;
    }
    double d;
    memcpy(&d, p, sizeof d);
    return d;
}

/*
 * _polynomial._normalising of the `count` finite pixels (us[i], vs[i]), the sample already
 * taken: (k, cu, cv) into out; ds is scratch for `count` values.
 */
static void normalise_sample(const double *us, const double *vs, double *ds, Py_ssize_t count,
                             double out[3])
{
    double k = 1.0, cu = 0.0, cv = 0.0;
    if (count > 0) {
        /* Select in a copy: us and vs stay paired for the spread. */
        double mu, mv;
        memcpy(ds, us, (size_t)count * sizeof(double));
        mu = median(ds, count);
        memcpy(ds, vs, (size_t)count * sizeof(double));
        mv = median(ds, count);
        if (isfinite(mu) && isfinite(mv)) {
            for (Py_ssize_t i = 0; i < count; ++i) {
                double du = us[i] - mu, dv = vs[i] - mv;
                ds[i] = sqrt(du * du + dv * dv);
            }
            double spread = median(ds, count);
            if (isfinite(spread)) {
                k = 1.0 / (spread > 1.0 ? spread : 1.0);
                cu = mu;
                cv = mv;
            }
        }
    }
    out[0] = k;
    out[1] = cu;
    out[2] = cv;
}

/*
 * _polynomial._normalising of the vectors u, v (n values each, any stride): (k, cu, cv) into
 * out. Returns -1 (with MemoryError set, the GIL held) if the sample cannot be allocated.
 */
static int normalise(const Py_buffer *ub, const Py_buffer *vb, Py_ssize_t sample, double out[3])
{
    Py_ssize_t n = ub->shape[0];
    Py_ssize_t step = n > sample ? (n + sample - 1) / sample : 1;
    Py_ssize_t m = (n + step - 1) / step;
    double *buf = PyMem_Malloc((size_t)(3 * (m > 0 ? m : 1)) * sizeof(double));
    if (!buf) {
        PyErr_NoMemory();
        return -1;
    }
    double *us = buf, *vs = buf + m, *ds = buf + 2 * m;
    Py_ssize_t count = 0;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < n; i += step) {
        double u = vector_at(ub, i), v = vector_at(vb, i);
        if (isfinite(u) && isfinite(v)) {
            us[count] = u;
            vs[count] = v;
            ++count;
        }
    }
    normalise_sample(us, vs, ds, count, out);
    Py_END_ALLOW_THREADS
    PyMem_Free(buf);
    return 0;
}

/*
 * _polynomial._quantised: k to the power of two at or below it, the centre to a multiple of
 * 0.125 / k (rint rounds half to even, as Python's round does); unchanged if that grid
 * overflows. The same bits as the Python code, signs of zero included.
 */
static void quantise(double frame[3])
{
    int exponent;
    (void)frexp(frame[0], &exponent);
    double kq = ldexp(1.0, exponent - 1);
    double grid = 0.125 / kq;
    if (!isfinite(grid))
        return;
    frame[0] = kq;
    /* + 0.0: Python's round gives the integer 0, never -0, for -0.5 <= x <= 0. */
    frame[1] = (rint(frame[1] / grid) + 0.0) * grid;
    frame[2] = (rint(frame[2] / grid) + 0.0) * grid;
}

PyObject *py_normalising(PyObject *self, PyObject *args)
{
    (void)self;
    PyObject *uo, *vo;
    Py_ssize_t sample;
    if (!PyArg_ParseTuple(args, "OOn", &uo, &vo, &sample))
        return NULL;
    Py_buffer ub, vb;
    if (PyObject_GetBuffer(uo, &ub, PyBUF_STRIDED_RO | PyBUF_FORMAT) < 0)
        return NULL;
    if (PyObject_GetBuffer(vo, &vb, PyBUF_STRIDED_RO | PyBUF_FORMAT) < 0) {
        PyBuffer_Release(&ub);
        return NULL;
    }
    PyObject *result = NULL;
    double frame[3];
    if (!is_float_vector(&ub) || !is_float_vector(&vb) || ub.shape[0] != vb.shape[0] ||
        sample < 1)
        PyErr_SetString(PyExc_ValueError, "u, v: two float64 or float32 vectors of one length");
    else if (normalise(&ub, &vb, sample, frame) == 0)
        result = Py_BuildValue("(ddd)", frame[0], frame[1], frame[2]);
    PyBuffer_Release(&ub);
    PyBuffer_Release(&vb);
    return result;
}

PyObject *py_frames(PyObject *self, PyObject *args)
{
    (void)self;
    PyObject *objects[4];
    Py_ssize_t sample;
    if (!PyArg_ParseTuple(args, "OOOOn", &objects[0], &objects[1], &objects[2], &objects[3],
                          &sample))
        return NULL;
    Py_buffer bufs[4];
    int got = 0;
    PyObject *result = NULL;
    for (; got < 4; ++got)
        if (PyObject_GetBuffer(objects[got], &bufs[got], PyBUF_STRIDED_RO | PyBUF_FORMAT) < 0)
            goto done;
    int shapes_ok = sample >= 1;
    for (int i = 0; i < 4; ++i)
        shapes_ok &= is_float_vector(&bufs[i]) && bufs[i].shape[0] == bufs[0].shape[0];
    if (!shapes_ok) {
        PyErr_SetString(PyExc_ValueError,
                        "u0, v0, u1, v1: four float64 or float32 vectors of one length");
        goto done;
    }
    double f0[3], f1[3];
    if (normalise(&bufs[0], &bufs[1], sample, f0) < 0 ||
        normalise(&bufs[2], &bufs[3], sample, f1) < 0)
        goto done;
    quantise(f0);
    quantise(f1);
    result = Py_BuildValue("((ddd)(ddd))", f0[0], f0[1], f0[2], f1[0], f1[1], f1[2]);
done:
    for (int i = 0; i < got; ++i)
        PyBuffer_Release(&bufs[i]);
    return result;
}

/*
 * image_frames(xs, seen, V, sample, frames): for each of the V views of xs ((V, S, 2) float64)
 * the quantised frame of its image from the rows it saw (seen: (V, S) uint8), as
 * _multiview._image_frames takes them: every ceil(count / sample)-th such row, or the one pixel
 * (0, 0) where there is none; into frames ((V, 3) float64).
 */
PyObject *py_image_frames(PyObject *self, PyObject *args)
{
    (void)self;
    Py_buffer xs, seen, frames;
    Py_ssize_t V, sample;
    if (!PyArg_ParseTuple(args, "y*y*nnw*", &xs, &seen, &V, &sample, &frames))
        return NULL;
    Py_buffer *all[] = {&xs, &seen, &frames};
    PyObject *result = NULL;
    Py_ssize_t S = V > 0 ? seen.len / V : 0;
    if (V < 1 || sample < 1 || seen.len != V * S) {
        PyErr_SetString(PyExc_ValueError, "image_frames: V >= 1 views of S rows and sample >= 1");
    } else if (check_len(&xs, 2 * V * S, 8, "xs") && check_len(&frames, 3 * V, 8, "frames")) {
        Py_ssize_t m = S < sample ? (S > 0 ? S : 1) : sample; /* values a sample holds */
        double *buf = malloc((size_t)(3 * m) * sizeof(double) +
                             (size_t)(S > 0 ? S : 1) * sizeof(Py_ssize_t));
        if (buf == NULL) {
            PyErr_NoMemory();
        } else {
            double *us = buf, *vs = buf + m, *ds = buf + 2 * m;
            Py_ssize_t *rows = (Py_ssize_t *)(buf + 3 * m);
            const double *x = xs.buf;
            const uint8_t *o = seen.buf;
            double *out = frames.buf;
            Py_BEGIN_ALLOW_THREADS
            for (Py_ssize_t v = 0; v < V; ++v) {
                Py_ssize_t count = 0, taken = 0;
                for (Py_ssize_t r = 0; r < S; ++r) { /* branch-free: seen is unpredictable */
                    rows[count] = r;
                    count += o[v * S + r] != 0;
                }
                Py_ssize_t step = count > sample ? (count + sample - 1) / sample : 1;
                for (Py_ssize_t q = 0; q < count; q += step, ++taken) {
                    const double *p = x + 2 * (v * S + rows[q]);
                    us[taken] = p[0];
                    vs[taken] = p[1];
                }
                if (taken == 0) { /* a camera that saw no row: any plausible frame will do */
                    us[0] = vs[0] = 0.0;
                    taken = 1;
                }
                normalise_sample(us, vs, ds, taken, out + 3 * v);
                quantise(out + 3 * v);
            }
            Py_END_ALLOW_THREADS
            free(buf);
            result = Py_None;
            Py_INCREF(result);
        }
    }
    release_all(all, sizeof all / sizeof all[0]);
    return result;
}
