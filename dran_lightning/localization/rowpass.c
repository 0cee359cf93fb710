/* Row passes of sparse-to-dense matching over a similarity block (bfloat16 or float32): the
 * optional compiled part of matching.py, built at install time as the extension module
 * dran_lightning.localization._rowpass (setup.py). native.py checks every shape, dtype and
 * stride before a pointer reaches this file; the semantics are documented there and in
 * matching.py (decide_rows).
 *
 * Each row of the block is reduced while it sits in the cache (a 49152-cell row is 96 KB in
 * bf16): one pass for the first maximum, then the counts of the ratio test, then (screening
 * only) the float32 rescoring of the cells that can reach the peak, and for a row the bound
 * leaves undecided the float32 similarities of the cells whose bound straddles its threshold
 * (Group). Torch needs a float32 copy, a max with indices, comparisons, sums and gathers for the
 * same, each a pass of its own, and recomputes an undecided row over all its cells.
 *
 * Arithmetic: built with -ffp-contract=off, so that `a * b + c` and `x + e` round like the
 * float32 tensor operations they replace; comparisons are exact, so the counts equal torch's.
 * One build serves every x86-64 CPU: the row functions are compiled for AVX-512, AVX2 and the
 * baseline ISA (KERNELS), and the module picks once, at import, the best the CPU runs, or the
 * one ATEN_CPU_CAPABILITY names (avx2, default), as torch does, so that a machine can compute
 * as a smaller one does (isa() says which).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <pthread.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#define X86_KERNELS 1
#else
#define X86_KERNELS 0
#endif
/* The helpers are forced inline, so that every kernel compiles them for its own ISA (a plain
 * `static inline` helper may be compiled once, for the baseline ISA, and called from each). */
#if defined(__GNUC__) || defined(__clang__)
#define INLINE inline __attribute__((always_inline))
#else
#define INLINE inline
#endif

#define BLOCK 64 /* cells per vectorised step of the maximum and of the candidates' scan */
#define LANES 16 /* partial sums of a float32 dot product */

/* Integers that order like the values they encode (finite values; -0 ranks as +0). */
static INLINE int16_t bf16_key(uint16_t bits) {
    int16_t s = (int16_t)bits;
    int16_t key = (int16_t)(s ^ ((s >> 15) & 0x7fff));
    return bits == 0x8000 ? 0 : key;
}

static INLINE int32_t f32_key(float f) {
    int32_t s;
    memcpy(&s, &f, sizeof s);
    int32_t key = s ^ ((s >> 31) & 0x7fffffff);
    return s == INT32_MIN ? 0 : key;
}

static INLINE float bf16_value(uint16_t bits) {
    uint32_t u = (uint32_t)bits << 16;
    float f;
    memcpy(&f, &u, sizeof f);
    return f;
}

/* First index of the row maximum. */
static INLINE int64_t argmax_bf16(const uint16_t *x, int64_t n) {
    int16_t top = INT16_MIN;
    int64_t start = 0, full = n - n % BLOCK;
    for (int64_t b = 0; b < full; b += BLOCK) {
        int16_t m = INT16_MIN;
        for (int j = 0; j < BLOCK; ++j) {
            int16_t key = bf16_key(x[b + j]);
            m = key > m ? key : m;
        }
        if (m > top) {
            top = m;
            start = b;
        }
    }
    for (int64_t j = full; j < n; ++j) {
        if (bf16_key(x[j]) > top) {
            top = bf16_key(x[j]);
            start = j;
        }
    }
    while (bf16_key(x[start]) != top) ++start; /* the earlier blocks all stay below top */
    return start;
}

/* The row maximum as an ordering key (see f32_key). */
static INLINE int32_t max_key(const float *x, int64_t n) {
    int32_t top = INT32_MIN;
    for (int64_t j = 0; j < n; ++j) {
        int32_t key = f32_key(x[j]);
        top = key > top ? key : top;
    }
    return top;
}

/* First index of the row maximum: the first block of BLOCK cells that reaches it, then the
 * cell within that block. */
static INLINE int64_t argmax_f32(const float *x, int64_t n) {
    int32_t top = INT32_MIN;
    int64_t start = 0;
    for (int64_t b = 0; b < n; b += BLOCK) {
        int32_t m = max_key(x + b, b + BLOCK < n ? BLOCK : n - b);
        if (m > top) {
            top = m;
            start = b;
        }
    }
    while (f32_key(x[start]) != top) ++start;
    return start;
}

static INLINE float key_value(int32_t key) {
    int32_t bits = key >= 0 ? key : key ^ 0x7fffffff;
    float f;
    memcpy(&f, &bits, sizeof f);
    return f;
}

static INLINE float dot(const float *a, const float *b, int64_t n) {
    float acc[LANES] = {0};
    int64_t full = n - n % LANES;
    for (int64_t i = 0; i < full; i += LANES)
        for (int j = 0; j < LANES; ++j) acc[j] += a[i + j] * b[i + j];
    float s = 0.0f;
    for (int j = 0; j < LANES; ++j) s += acc[j];
    for (int64_t i = full; i < n; ++i) s += a[i] * b[i];
    return s;
}

typedef struct {
    const void *sim; /* (rows, cols) block, row stride ld */
    int64_t ld, cols, k;
    float ratio2;
    const float *r, *q; /* screening: float32 rows (stride ldr) and cells (stride ldq) */
    int64_t ldr, ldq, channels;
    const float *slack, *exact_slack; /* per row */
    const float *row_res, *cell_res;  /* per row and per cell, or NULL */
    int resolve;                      /* screening: resolve the undecided rows (see Group) */
    float *best;
    int64_t *cell;
    uint8_t *passed, *undecided;
} Pass;

#define GROUP 128 /* undecided rows resolved together (at most 255: uint8 indices) */
#define GROUP_BYTES (64 << 20) /* fewer rows per group where rows are longer */

/* Undecided rows of one thread waiting for the float32 similarities of their band: the cells
 * whose bounds straddle the row's float32 threshold t (S' - e <= t < S' + e). Each row's band
 * is a list of cells; flush_group() visits the cells in order and computes, for each, the
 * products with every waiting row whose band holds it, so that a cell row is read from memory
 * once per group instead of once per row. */
typedef struct {
    int count, capacity; /* capacity: GROUP, or fewer rows of many cells (GROUP_BYTES) */
    int64_t row[GROUP], surely[GROUP], start[GROUP + 1];
    float t[GROUP];
    int32_t *band;    /* capacity * cols: the rows' bands, one after the other */
    int64_t *offset;  /* cols + 1: the bands inverted, per cell ... */
    uint8_t *waiting; /* capacity * cols: ... the waiting rows (indices into row[]) */
} Group;

typedef struct {
    float *upper, *row; /* cols floats each */
    Group *group;       /* NULL: undecided rows stay undecided */
} Scratch;

/* One row's pass. */
typedef void (*RowFn)(const Pass *, int64_t, Scratch *);

/* The bf16 correlation's own ratio test: best, first best cell, fewer than k above ratio2 * best. */
static INLINE void bf16_row(const Pass *p, int64_t i, Scratch *scratch) {
    (void)scratch;
    const uint16_t *x = (const uint16_t *)p->sim + i * p->ld;
    int64_t c = argmax_bf16(x, p->cols), above = 0;
    float best = bf16_value(x[c]), t = p->ratio2 * best;
    for (int64_t j = 0; j < p->cols; ++j) above += bf16_value(x[j]) > t;
    p->best[i] = best;
    p->cell[i] = c;
    p->passed[i] = above < p->k;
}

/* The float32 maximum of row i and its first cell: among the cells whose S' + e (`upper`) can
 * reach `reach`, the float32 value at the screen's peak minus the rounding slack. */
static INLINE void row_maximum(const Pass *p, int64_t i, const float *upper, int64_t peak,
                               float at_peak, float reach, float *best, int64_t *cell) {
    const float *r = p->r + i * p->ldr;
    const int64_t n = p->cols;
    float top = at_peak;
    int64_t first = peak;
    for (int64_t s = 0; s < n; s += BLOCK) {
        int64_t end = s + BLOCK < n ? s + BLOCK : n, any = 0;
        for (int64_t j = s; j < end; ++j) any += upper[j] >= reach;
        for (int64_t j = s; any && j < end; ++j) {
            if (!(upper[j] >= reach) || j == peak) continue;
            float v = dot(r, p->q + j * p->ldq, p->channels);
            if (v > top || (v == top && j < first)) {
                top = v;
                first = j;
            }
        }
    }
    *best = top;
    *cell = first;
}

/* The float32 similarities of the waiting rows' bands, cell by cell, then their decisions. */
static INLINE void flush_group(const Pass *p, Group *g) {
    const int64_t n = p->cols;
    int64_t above[GROUP] = {0};
    if (g->count == 0) return;
    memset(g->offset, 0, (size_t)(n + 1) * sizeof *g->offset);
    for (int w = 0; w < g->count; ++w)
        for (int64_t e = g->start[w]; e < g->start[w + 1]; ++e) ++g->offset[g->band[e] + 1];
    for (int64_t j = 0; j < n; ++j) g->offset[j + 1] += g->offset[j];
    for (int w = 0; w < g->count; ++w) /* offset[j] runs to the end of cell j's list ... */
        for (int64_t e = g->start[w]; e < g->start[w + 1]; ++e)
            g->waiting[g->offset[g->band[e]]++] = (uint8_t)w;
    for (int64_t j = 0, begin = 0; j < n; begin = g->offset[j++]) { /* ... and back to its start */
        const float *q = p->q + j * p->ldq;
        for (int64_t e = begin; e < g->offset[j]; ++e) {
            int w = g->waiting[e];
            above[w] += dot(p->r + g->row[w] * p->ldr, q, p->channels) > g->t[w];
        }
    }
    for (int w = 0; w < g->count; ++w) {
        p->passed[g->row[w]] = (uint8_t)(g->surely[w] + above[w] < p->k);
        p->undecided[g->row[w]] = 0;
    }
    g->count = 0;
}

/* Resolve undecided row i (float32 row `x`, `upper` = S' + e): its float32 maximum m, then with
 * t = ratio2 * m the count of cells surely above t (S' - e > t) and the band; a row the two
 * counts decide is done, the others wait in the group for the similarities of their band. */
static INLINE void resolve_row(const Pass *p, int64_t i, const float *x, const float *upper,
                               int64_t peak, float at_peak, Group *g) {
    const float *b = p->cell_res;
    const float c = p->slack[i], a = b ? p->row_res[i] : 0.0f;
    const int64_t n = p->cols;
    float best;
    int64_t cell, surely = 0, width = 0;
    row_maximum(p, i, upper, peak, at_peak, at_peak - p->exact_slack[i], &best, &cell);
    p->best[i] = best;
    p->cell[i] = cell;
    float t = p->ratio2 * best;
    int32_t *band = g->band + g->start[g->count]; /* start[0] stays 0 */
    for (int64_t j = 0; j < n; ++j) {
        float lower = b ? x[j] - (a * b[j] + c) : x[j] - c;
        surely += lower > t;
        band[width] = (int32_t)j;
        width += !(lower > t) & (upper[j] > t);
    }
    if (surely >= p->k || surely + width < p->k) { /* decided without the band */
        p->passed[i] = (uint8_t)(surely < p->k);
        p->undecided[i] = 0;
        return;
    }
    g->row[g->count] = i;
    g->surely[g->count] = surely;
    g->t[g->count] = t;
    g->start[g->count + 1] = g->start[g->count] + width;
    if (++g->count == g->capacity) flush_group(p, g);
}

/* matching.decide_rows for one float32 row `x` (a bf16 row is converted first), with the
 * scratch `upper` of `cols` floats; the entry bound is a * b[j] + c (b = NULL: c). */
static INLINE void screen_row(const Pass *p, int64_t i, const float *x, Scratch *scratch) {
    const float *r = p->r + i * p->ldr, *b = p->cell_res;
    const float c = p->slack[i], a = b ? p->row_res[i] : 0.0f;
    const int64_t n = p->cols;
    float *upper = scratch->upper;
    int64_t peak = argmax_f32(x, n), maybe_above = 0;
    float at_peak = dot(r, p->q + peak * p->ldq, p->channels);
    float reach = at_peak - p->exact_slack[i], t_pass = p->ratio2 * reach;
    if (b) {
        for (int64_t j = 0; j < n; ++j) {
            upper[j] = x[j] + (a * b[j] + c);
            maybe_above += upper[j] > t_pass;
        }
    } else {
        for (int64_t j = 0; j < n; ++j) {
            upper[j] = x[j] + c;
            maybe_above += upper[j] > t_pass;
        }
    }
    int passed = maybe_above < p->k;
    p->passed[i] = (uint8_t)passed;
    if (!passed) { /* does it surely fail? */
        float t_fail = p->ratio2 * key_value(max_key(upper, n));
        int64_t surely_above = 0;
        if (b) {
            for (int64_t j = 0; j < n; ++j) surely_above += x[j] - (a * b[j] + c) > t_fail;
        } else {
            for (int64_t j = 0; j < n; ++j) surely_above += x[j] - c > t_fail;
        }
        p->undecided[i] = (uint8_t)(surely_above < p->k);
        p->best[i] = x[peak];
        p->cell[i] = peak;
        if (p->undecided[i] && scratch->group)
            resolve_row(p, i, x, upper, peak, at_peak, scratch->group);
        return;
    }
    p->undecided[i] = 0;
    row_maximum(p, i, upper, peak, at_peak, reach, &p->best[i], &p->cell[i]);
}

static INLINE void screen_row_f32(const Pass *p, int64_t i, Scratch *scratch) {
    screen_row(p, i, (const float *)p->sim + i * p->ld, scratch);
}

static INLINE void screen_row_bf16(const Pass *p, int64_t i, Scratch *scratch) {
    const uint16_t *x = (const uint16_t *)p->sim + i * p->ld;
    for (int64_t j = 0; j < p->cols; ++j) scratch->row[j] = bf16_value(x[j]);
    screen_row(p, i, scratch->row, scratch);
}

static INLINE void flush(const Pass *p, Scratch *scratch) {
    if (scratch->group) flush_group(p, scratch->group);
}

typedef void (*FlushFn)(const Pass *, Scratch *);

typedef struct {
    const char *name;
    RowFn bf16_row, screen_row_f32, screen_row_bf16;
    FlushFn flush;
} Kernels;

/* The row functions compiled for one ISA (`target`: a function attribute, or nothing). */
#define KERNELS(isa, target)                                                                    \
    target static void bf16_row_##isa(const Pass *p, int64_t i, Scratch *s) {                 \
        bf16_row(p, i, s);                                                                      \
    }                                                                                           \
    target static void screen_row_f32_##isa(const Pass *p, int64_t i, Scratch *s) {           \
        screen_row_f32(p, i, s);                                                                \
    }                                                                                           \
    target static void screen_row_bf16_##isa(const Pass *p, int64_t i, Scratch *s) {          \
        screen_row_bf16(p, i, s);                                                               \
    }                                                                                           \
    target static void flush_##isa(const Pass *p, Scratch *s) { flush(p, s); }                 \
    static const Kernels kernels_##isa = {#isa, bf16_row_##isa, screen_row_f32_##isa,          \
                                          screen_row_bf16_##isa, flush_##isa};

#if X86_KERNELS
KERNELS(avx512, __attribute__((target("avx512f,avx512bw"))))
KERNELS(avx2, __attribute__((target("avx2"))))
#endif
KERNELS(baseline, )

/* The kernels of this process: the best the CPU runs, at most what ATEN_CPU_CAPABILITY allows
 * (torch's variable: "avx2" or "default" cap it, other values leave the choice to the CPU). */
static const Kernels *choose_kernels(void) {
    const char *cap = getenv("ATEN_CPU_CAPABILITY");
    int level = cap == NULL ? 2 : strcmp(cap, "avx2") == 0 ? 1 : strcmp(cap, "default") == 0 ? 0 : 2;
#if X86_KERNELS
    __builtin_cpu_init();
    if (level >= 2 && __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw"))
        return &kernels_avx512;
    if (level >= 1 && __builtin_cpu_supports("avx2")) return &kernels_avx2;
#endif
    (void)level;
    return &kernels_baseline;
}

static const Kernels *kernels;

typedef struct {
    const Pass *pass;
    RowFn fn;
    int64_t begin, end;
    int failed; /* no memory for the scratch */
} Chunk;

static void free_group(Group *g) {
    if (g == NULL) return;
    free(g->band);
    free(g->offset);
    free(g->waiting);
    free(g);
}

/* The group of a thread, or NULL where its memory cannot be had (its rows then stay undecided,
 * and matching.recompute takes them). */
static Group *new_group(int64_t cols) {
    Group *g = calloc(1, sizeof *g);
    if (g == NULL) return NULL;
    int64_t rows = GROUP_BYTES / (cols * (int64_t)(sizeof *g->band + 1));
    g->capacity = rows < 1 ? 1 : rows > GROUP ? GROUP : (int)rows;
    g->band = malloc((size_t)g->capacity * cols * sizeof *g->band);
    g->offset = malloc((size_t)(cols + 1) * sizeof *g->offset);
    g->waiting = malloc((size_t)g->capacity * cols);
    if (g->band && g->offset && g->waiting) return g;
    free_group(g);
    return NULL;
}

static void *run_chunk(void *arg) {
    Chunk *chunk = (Chunk *)arg;
    const Pass *p = chunk->pass;
    Scratch scratch = {malloc(2 * (size_t)p->cols * sizeof(float)), NULL,
                       p->resolve ? new_group(p->cols) : NULL};
    if (scratch.upper == NULL) {
        chunk->failed = 1;
        free_group(scratch.group);
        return NULL;
    }
    scratch.row = scratch.upper + p->cols;
    for (int64_t i = chunk->begin; i < chunk->end; ++i) chunk->fn(p, i, &scratch);
    kernels->flush(p, &scratch);
    free(scratch.upper);
    free_group(scratch.group);
    return NULL;
}

/* Rows split in contiguous chunks over `threads` threads (the caller's among them); 0, or -1
 * where a scratch could not be allocated. */
static int run_rows(const Pass *p, RowFn fn, int64_t rows, int threads) {
    enum { MAX_THREADS = 256 };
    Chunk chunks[MAX_THREADS];
    pthread_t ids[MAX_THREADS];
    uint8_t created[MAX_THREADS] = {0};
    if (threads > MAX_THREADS) threads = MAX_THREADS;
    if (threads > rows) threads = (int)rows;
    if (threads < 1) threads = 1;
    int64_t step = (rows + threads - 1) / threads;
    for (int t = 0; t < threads; ++t) {
        int64_t begin = t * step, end = begin + step < rows ? begin + step : rows;
        chunks[t] = (Chunk){p, fn, begin, end, 0};
    }
    for (int t = 1; t < threads; ++t)
        created[t] = pthread_create(&ids[t], NULL, run_chunk, &chunks[t]) == 0;
    run_chunk(&chunks[0]);
    int failed = chunks[0].failed;
    for (int t = 1; t < threads; ++t) {
        if (created[t])
            pthread_join(ids[t], NULL);
        else
            run_chunk(&chunks[t]); /* no thread could start: this one does the chunk */
        failed |= chunks[t].failed;
    }
    return failed ? -1 : 0;
}

/* bf16_rows(sim, rows, cols, ld, ratio2, k, best, cell, passed, threads): addresses as ints. */
static PyObject *py_bf16_rows(PyObject *self, PyObject *args) {
    unsigned long long sim, best, cell, passed;
    long long rows, cols, ld, k;
    float ratio2;
    int threads;
    if (!PyArg_ParseTuple(args, "KLLLfLKKKi", &sim, &rows, &cols, &ld, &ratio2, &k, &best, &cell,
                          &passed, &threads))
        return NULL;
    Pass p = {.sim = (const void *)(uintptr_t)sim, .ld = ld, .cols = cols, .k = k,
              .ratio2 = ratio2, .best = (float *)(uintptr_t)best,
              .cell = (int64_t *)(uintptr_t)cell, .passed = (uint8_t *)(uintptr_t)passed};
    int status;
    Py_BEGIN_ALLOW_THREADS status = run_rows(&p, kernels->bf16_row, rows, threads);
    Py_END_ALLOW_THREADS if (status) return PyErr_NoMemory();
    Py_RETURN_NONE;
}

/* screen_rows(sim, sim_is_bf16, rows, cols, ld, ratio2, k, r, ldr, q, ldq, channels, slack,
 * exact_slack, row_res, cell_res, resolve, best, cell, passed, undecided, threads): addresses as
 * ints, row_res = cell_res = 0 for a bound per row. */
static PyObject *py_screen_rows(PyObject *self, PyObject *args) {
    unsigned long long sim, r, q, slack, exact, row_res, cell_res, best, cell, passed, undecided;
    long long rows, cols, ld, k, ldr, ldq, channels;
    float ratio2;
    int bf16, resolve, threads;
    if (!PyArg_ParseTuple(args, "KiLLLfLKLKLLKKKKiKKKKi", &sim, &bf16, &rows, &cols, &ld, &ratio2,
                          &k, &r, &ldr, &q, &ldq, &channels, &slack, &exact, &row_res, &cell_res,
                          &resolve, &best, &cell, &passed, &undecided, &threads))
        return NULL;
    Pass p = {.sim = (const void *)(uintptr_t)sim, .ld = ld, .cols = cols, .k = k,
              .ratio2 = ratio2, .r = (const float *)(uintptr_t)r,
              .q = (const float *)(uintptr_t)q, .ldr = ldr, .ldq = ldq, .channels = channels,
              .slack = (const float *)(uintptr_t)slack,
              .exact_slack = (const float *)(uintptr_t)exact,
              .row_res = (const float *)(uintptr_t)row_res,
              .cell_res = (const float *)(uintptr_t)cell_res, .resolve = resolve,
              .best = (float *)(uintptr_t)best,
              .cell = (int64_t *)(uintptr_t)cell, .passed = (uint8_t *)(uintptr_t)passed,
              .undecided = (uint8_t *)(uintptr_t)undecided};
    RowFn fn = bf16 ? kernels->screen_row_bf16 : kernels->screen_row_f32;
    int status;
    Py_BEGIN_ALLOW_THREADS status = run_rows(&p, fn, rows, threads);
    Py_END_ALLOW_THREADS if (status) return PyErr_NoMemory();
    Py_RETURN_NONE;
}

static PyObject *py_isa(PyObject *self, PyObject *args) {
    (void)self;
    (void)args;
    return PyUnicode_FromString(kernels->name);
}

static PyMethodDef methods[] = {
    {"isa", py_isa, METH_NOARGS, "The ISA the row functions of this process were compiled for."},
    {"bf16_rows", py_bf16_rows, METH_VARARGS, "Ratio test of a bf16 block (see native.py)."},
    {"screen_rows", py_screen_rows, METH_VARARGS, "Screened ratio test (see native.py)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_rowpass", "Compiled row passes of matching (see native.py).", -1,
    methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__rowpass(void) {
    kernels = choose_kernels();
    return PyModule_Create(&module);
}
