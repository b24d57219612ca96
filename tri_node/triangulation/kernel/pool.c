/*
 * The worker pool that calls split their rows over (see the task type in kernel.h), and
 * parallel_rows, which splits a call's rows between the calling thread and the pool.
 */
#include "kernel.h"

unsigned pool_generation;

#if !defined(_WIN32)

static pthread_mutex_t pool_lock = PTHREAD_MUTEX_INITIALIZER;
static pthread_cond_t pool_work = PTHREAD_COND_INITIALIZER;
static pthread_cond_t pool_done = PTHREAD_COND_INITIALIZER;
static task *queue_head, *queue_tail;
static int pool_workers;

static long long now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (long long)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static void cpu_relax(void)
{
#if defined(__x86_64__) || defined(__i386__)
    __builtin_ia32_pause();
#endif
}

/* Poll *flag (a pointer or int read atomically) until it is non-zero or `ns` passed. */
#define SPIN_UNTIL(expr, ns)                                                               \
    do {                                                                                   \
        long long spin_end = now_ns() + (ns);                                              \
        for (int spin_i = 1; !(expr); ++spin_i) {                                          \
            cpu_relax();                                                                   \
            if ((spin_i & 63) == 0 && now_ns() > spin_end)                                 \
                break;                                                                     \
        }                                                                                  \
    } while (0)

static int pool_sleepers; /* workers blocked on pool_work */

static void *worker_main(void *arg)
{
    (void)arg;
    long long spin_ns = SPIN_NS;
    pthread_mutex_lock(&pool_lock);
    for (;;) {
        if (queue_head == NULL) {
            pthread_mutex_unlock(&pool_lock);
            SPIN_UNTIL(__atomic_load_n(&queue_head, __ATOMIC_ACQUIRE) != NULL, spin_ns);
            pthread_mutex_lock(&pool_lock);
            while (queue_head == NULL) {
                ++pool_sleepers;
                pthread_cond_wait(&pool_work, &pool_lock);
                --pool_sleepers;
            }
        }
        task *t = queue_head;
        queue_head = t->next;
        if (queue_head == NULL)
            queue_tail = NULL;
        t->started = 1;
        spin_ns = t->spin_ns;
        pthread_mutex_unlock(&pool_lock);
        t->fn(t->ctx, t->lo, t->hi);
        pthread_mutex_lock(&pool_lock);
        __atomic_store_n(&t->done, 1, __ATOMIC_RELEASE);
        pthread_cond_broadcast(&pool_done);
    }
    return NULL;
}

/* In a forked child only the forking thread exists: forget the parent's workers and queue. */
static void pool_after_fork(void)
{
    pthread_mutex_init(&pool_lock, NULL);
    pthread_cond_init(&pool_work, NULL);
    pthread_cond_init(&pool_done, NULL);
    queue_head = queue_tail = NULL;
    pool_workers = pool_sleepers = 0;
    ++pool_generation;
}

int pool_submit(task *t, int workers)
{
    if (workers > MAX_THREADS - 1)
        workers = MAX_THREADS - 1;
    pthread_mutex_lock(&pool_lock);
    while (pool_workers < workers) {
        pthread_t id;
        pthread_attr_t attr;
        int ok = pthread_attr_init(&attr) == 0;
        ok = ok && pthread_attr_setdetachstate(&attr, PTHREAD_CREATE_DETACHED) == 0 &&
             pthread_create(&id, &attr, worker_main, NULL) == 0;
        pthread_attr_destroy(&attr);
        if (!ok)
            break;
        ++pool_workers;
    }
    if (pool_workers == 0) {
        pthread_mutex_unlock(&pool_lock);
        return 0;
    }
    t->started = t->done = 0;
    t->generation = pool_generation;
    t->next = NULL;
    if (queue_tail != NULL)
        queue_tail->next = t;
    else
        queue_head = t;
    queue_tail = t;
    if (pool_sleepers > 0)
        pthread_cond_signal(&pool_work);
    pthread_mutex_unlock(&pool_lock);
    return 1;
}

void pool_wait(task *t)
{
    pthread_mutex_lock(&pool_lock);
    int run_here = 0;
    if (t->generation != pool_generation) {
        run_here = !t->done; /* submitted before a fork: its worker is gone */
    } else if (!t->started) {
        task **link = &queue_head;
        task *previous = NULL;
        while (*link != NULL && *link != t) {
            previous = *link;
            link = &(*link)->next;
        }
        if (*link == t) {
            *link = t->next;
            if (queue_tail == t)
                queue_tail = previous;
            run_here = 1;
        }
    }
    if (!run_here && !t->done) {
        pthread_mutex_unlock(&pool_lock);
        SPIN_UNTIL(__atomic_load_n(&t->done, __ATOMIC_ACQUIRE), SPIN_NS);
        pthread_mutex_lock(&pool_lock);
        while (!t->done)
            pthread_cond_wait(&pool_done, &pool_lock);
    }
    pthread_mutex_unlock(&pool_lock);
    if (run_here) {
        t->fn(t->ctx, t->lo, t->hi);
        t->done = 1;
    }
}

int pool_init(void) { return pthread_atfork(NULL, NULL, pool_after_fork) == 0; }
#else /* no threads: every task runs on its owner's thread */
int pool_submit(task *t, int workers)
{
    (void)t;
    (void)workers;
    return 0;
}
void pool_wait(task *t) { (void)t; }
int pool_init(void) { return 1; }
#endif

/*
 * fn over [0, n) in `threads` contiguous ranges (multiples of CHUNK rows), the calling thread
 * taking the first and the pool the others. Rows are independent, so the result does not
 * depend on the split. A range no worker can take runs on the calling thread.
 */
void parallel_rows(range_fn fn, void *ctx, Py_ssize_t n, int threads)
{
    if (threads > MAX_THREADS)
        threads = MAX_THREADS;
    Py_ssize_t chunks = (n + CHUNK - 1) / CHUNK;
    if (threads > chunks)
        threads = (int)chunks;
    if (threads <= 1) {
        fn(ctx, 0, n);
        return;
    }
    task tasks[MAX_THREADS];
    int queued[MAX_THREADS] = {0};
    Py_ssize_t per = (chunks + threads - 1) / threads * CHUNK;
    for (int k = 0; k < threads; ++k) {
        tasks[k].fn = fn;
        tasks[k].ctx = ctx;
        tasks[k].spin_ns = SPIN_NS;
        tasks[k].lo = k * per < n ? k * per : n;
        tasks[k].hi = (k + 1) * per < n ? (k + 1) * per : n;
    }
    for (int k = 1; k < threads; ++k)
        queued[k] = pool_submit(&tasks[k], threads - 1);
    fn(ctx, tasks[0].lo, tasks[0].hi);
    for (int k = 1; k < threads; ++k) {
        if (queued[k])
            pool_wait(&tasks[k]);
        else
            fn(ctx, tasks[k].lo, tasks[k].hi);
    }
}

/* The rows of a parallel_blocks call, handed out a block at a time. */
typedef struct {
    range_fn fn;
    void *ctx;
    Py_ssize_t n;
    Py_ssize_t next; /* the first row not yet taken (atomic) */
} shared_blocks;

/* A range_fn that takes blocks until none is left (its own lo, hi are unused). */
static void take_blocks(void *ctx, Py_ssize_t lo, Py_ssize_t hi)
{
    (void)lo;
    (void)hi;
    shared_blocks *s = ctx;
    for (;;) {
        Py_ssize_t start = __atomic_fetch_add(&s->next, BLOCK_ROWS, __ATOMIC_RELAXED);
        if (start >= s->n)
            return;
        s->fn(s->ctx, start, start + BLOCK_ROWS < s->n ? start + BLOCK_ROWS : s->n);
    }
}

/*
 * fn over [0, n) in blocks of BLOCK_ROWS rows, the calling thread and up to threads - 1
 * workers each taking the next block as they become free. Unlike parallel_rows's fixed
 * ranges, a worker that wakes late takes fewer blocks, so the call never waits for a worker
 * that has not started: the caller has taken its share by then (pool_wait runs a task no
 * worker started, which then finds no block left). Rows are independent, so the result does
 * not depend on who took which block.
 */
void parallel_blocks(range_fn fn, void *ctx, Py_ssize_t n, int threads)
{
    Py_ssize_t blocks = (n + BLOCK_ROWS - 1) / BLOCK_ROWS;
    if (threads > MAX_THREADS)
        threads = MAX_THREADS;
    if (threads > blocks)
        threads = (int)blocks;
    if (threads <= 1) {
        fn(ctx, 0, n);
        return;
    }
    shared_blocks s = {fn, ctx, n, 0};
    task tasks[MAX_THREADS];
    int queued[MAX_THREADS] = {0};
    for (int k = 1; k < threads; ++k) {
        tasks[k].fn = take_blocks;
        tasks[k].ctx = &s;
        tasks[k].spin_ns = SPIN_NS;
        tasks[k].lo = tasks[k].hi = 0;
        queued[k] = pool_submit(&tasks[k], threads - 1);
    }
    take_blocks(&s, 0, 0);
    for (int k = 1; k < threads; ++k)
        if (queued[k])
            pool_wait(&tasks[k]);
}
