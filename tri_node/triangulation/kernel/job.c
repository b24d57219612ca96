/*
 * records_start() and its RecordsJob: the records pass of records.c on a worker thread of the
 * pool, while the caller's Python code goes on.
 */
#include "kernel.h"

/*
 * A records() call running on a pool thread (records_start). It holds its buffers, so the
 * arrays stay alive, until wait() (or its deallocation, which waits too). The rows are taken
 * in blocks of JOB_BLOCK from a shared counter, by the pool thread and, once it waits, by the
 * owner too: an owner that comes back before the job is done shares what is left instead of
 * idling. Rows are independent, so the result does not depend on who did which block.
 */
typedef struct {
    PyObject_HEAD
    Py_buffer b[RECORDS_BUFFERS];
    records_args a;
    task t;
    int held, queued;
    Py_ssize_t next; /* first row no thread has taken yet (atomic) */
    Py_ssize_t done; /* rows finished, over every thread (atomic) */
    int median_ok;   /* 0 if the median could not get its memory */
} RecordsJob;

#define JOB_BLOCK (4 * CHUNK)

/* Take blocks of the job's rows until none is left (task function; lo and hi unused). */
static void job_rows(void *ctx, Py_ssize_t lo, Py_ssize_t hi)
{
    (void)lo;
    (void)hi;
    RecordsJob *job = ctx;
    Py_ssize_t n = job->a.n;
    for (;;) {
#if defined(__GNUC__)
        Py_ssize_t start = __atomic_fetch_add(&job->next, JOB_BLOCK, __ATOMIC_RELAXED);
#else /* no pool without pthreads: one thread takes every block */
        Py_ssize_t start = job->next;
        job->next += JOB_BLOCK;
#endif
        if (start >= n)
            return;
        Py_ssize_t end = start + JOB_BLOCK < n ? start + JOB_BLOCK : n;
        records_range(&job->a, start, end);
#if defined(__GNUC__)
        /* A row needs the general path: the caller drops these records. The blocks not taken
         * yet lie after it, so the first such row is already known. */
        if (__atomic_load_n(&job->a.first_bad, __ATOMIC_RELAXED) < n)
            return;
        /* The thread that finishes the last block (all rows done) takes the median, so that
         * the owner does not read the errors another core wrote. */
        if (__atomic_add_fetch(&job->done, end - start, __ATOMIC_ACQ_REL) == n)
            job->median_ok = records_median(&job->a);
#else
        if (job->a.first_bad < n)
            return;
        job->done += end - start;
        if (job->done == n)
            job->median_ok = records_median(&job->a);
#endif
    }
}

static void job_settle(RecordsJob *job)
{
    if (!job->held)
        return;
    if (job->queued) {
        Py_BEGIN_ALLOW_THREADS
        if (job->t.generation != pool_generation) {
            /* Started before a fork: this child has no pool thread, and the block that thread
             * was doing is not done here. Do every row again (same values). */
            if (!job->t.done) {
                job->next = 0;
                job->done = 0;
                job_rows(job, 0, 0);
            }
        } else {
            job_rows(job, 0, 0); /* share the blocks the pool thread has not taken yet */
            pool_wait(&job->t);  /* wait for the one it is doing (or run it: nothing left) */
        }
        Py_END_ALLOW_THREADS
    }
    release_buffers(job->b, RECORDS_BUFFERS);
    job->held = 0;
}

static PyObject *job_wait(PyObject *self, PyObject *unused)
{
    (void)unused;
    RecordsJob *job = (RecordsJob *)self;
    job_settle(job);
    if (!job->median_ok)
        return PyErr_NoMemory();
    return PyLong_FromSsize_t(job->a.first_bad);
}

static void job_dealloc(PyObject *self)
{
    job_settle((RecordsJob *)self);
    Py_TYPE(self)->tp_free(self);
}

static PyMethodDef job_methods[] = {
    {"wait", job_wait, METH_NOARGS,
     "wait() -> int: block until the rows are done (the GIL released), release the buffers and\n"
     "return what records() returns; later calls return it again."},
    {NULL, NULL, 0, NULL},
};

PyTypeObject RecordsJobType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "tri_node.triangulation._kernel.RecordsJob",
    .tp_basicsize = sizeof(RecordsJob),
    .tp_dealloc = job_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "A records() call running on a worker thread; see records_start.",
    .tp_methods = job_methods,
};

/* records_start(<the arguments of records>) -> RecordsJob: the same rows on a pool thread. */
PyObject *py_records_start(PyObject *self, PyObject *args)
{
    (void)self;
    RecordsJob *job = PyObject_New(RecordsJob, &RecordsJobType);
    if (job == NULL)
        return NULL;
    job->held = job->queued = 0;
    job->median_ok = 1;
    int threads;
    if (!records_arguments(args, job->b, &job->a, &threads)) {
        Py_DECREF(job);
        return NULL;
    }
    job->held = 1;
    job->next = 0;
    job->done = 0;
    job->median_ok = 1;
    job->t.fn = job_rows;
    job->t.ctx = job;
    job->t.spin_ns = JOB_SPIN_NS;
    job->t.lo = 0;
    job->t.hi = job->a.n;
    job->queued = pool_submit(&job->t, 1);
    if (!job->queued) { /* no thread could be started: do it now */
        Py_BEGIN_ALLOW_THREADS
        job_rows(job, 0, 0);
        Py_END_ALLOW_THREADS
    }
    return (PyObject *)job;
}
