/* Row passes of sparse-to-dense matching over a bfloat16 similarity block, compiled at first
 * use by native.py (plain C, no Python or torch headers; the loader and the semantics are
 * documented there and in matching.py).
 *
 * Each row of the block is reduced while it sits in the cache (a 49152-cell row is 96 KB):
 * one pass for the first maximum, then the counts of the ratio test, then (screening only) the
 * float32 rescoring of the cells that can reach the peak. Torch needs a float32 copy, a max with
 * indices, a comparison, a sum and a top-k for the same, each a pass of its own.
 *
 * Arithmetic: build with -ffp-contract=off, so that `ratio2 * best - err` rounds twice like the
 * two float32 tensor operations it replaces; comparisons are exact, so the counts equal torch's.
 */
#include <pthread.h>
#include <stdint.h>
#include <string.h>

#define BLOCK 64 /* cells per vectorised step of the maximum */
#define LANES 16 /* partial sums of a float32 dot product */

/* An int16 that orders like the bfloat16 value it encodes (finite values; -0 ranks as +0). */
static inline int16_t order_key(uint16_t bits) {
    int16_t s = (int16_t)bits;
    int16_t key = (int16_t)(s ^ ((s >> 15) & 0x7fff));
    return bits == 0x8000 ? 0 : key;
}

static inline float bf16_to_float(uint16_t bits) {
    uint32_t u = (uint32_t)bits << 16;
    float f;
    memcpy(&f, &u, sizeof f);
    return f;
}

/* First index of the row maximum. */
static int64_t row_argmax(const uint16_t *x, int64_t n) {
    int16_t top = INT16_MIN;
    int64_t start = 0, full = n - n % BLOCK;
    for (int64_t b = 0; b < full; b += BLOCK) {
        int16_t m = INT16_MIN;
        for (int j = 0; j < BLOCK; ++j) {
            int16_t key = order_key(x[b + j]);
            m = key > m ? key : m;
        }
        if (m > top) {
            top = m;
            start = b;
        }
    }
    for (int64_t j = full; j < n; ++j) {
        if (order_key(x[j]) > top) {
            top = order_key(x[j]);
            start = j;
        }
    }
    while (order_key(x[start]) != top) ++start; /* the earlier blocks all stay below top */
    return start;
}

/* Entries strictly above each of two thresholds. */
static void count_above(const uint16_t *x, int64_t n, float t1, float t2, int64_t *c1,
                        int64_t *c2) {
    int64_t a = 0, b = 0;
    for (int64_t j = 0; j < n; ++j) {
        float f = bf16_to_float(x[j]);
        a += f > t1;
        b += f > t2;
    }
    *c1 = a;
    *c2 = b;
}

static float dot(const float *a, const float *b, int64_t n) {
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
    const uint16_t *sim; /* (rows, cols) bf16 block, row stride ld */
    int64_t ld, cols, k;
    float ratio2;
    const float *r, *q, *err; /* screening: float32 rows (ldr), cells (ldq), bound per row */
    int64_t ldr, ldq, channels;
    float *best;
    int64_t *cell;
    uint8_t *passed, *undecided;
} Pass;

typedef void (*RowFn)(const Pass *, int64_t);

/* The bf16 correlation's own ratio test: best, first best cell, fewer than k above ratio2 * best. */
static void bf16_row(const Pass *p, int64_t i) {
    const uint16_t *x = p->sim + i * p->ld;
    int64_t c = row_argmax(x, p->cols), above, unused;
    float best = bf16_to_float(x[c]);
    count_above(x, p->cols, p->ratio2 * best, p->ratio2 * best, &above, &unused);
    p->best[i] = best;
    p->cell[i] = c;
    p->passed[i] = above < p->k;
}

/* matching._screened_rows for one row (see there for the bound). */
static void screen_row(const Pass *p, int64_t i) {
    const uint16_t *x = p->sim + i * p->ld;
    const float *r = p->r + i * p->ldr;
    float e = p->err[i];
    int64_t c = row_argmax(x, p->cols), surely_above, maybe_above;
    float peak = bf16_to_float(x[c]);
    float at_peak = dot(r, p->q + c * p->ldq, p->channels);
    float low = peak - e > at_peak ? peak - e : at_peak, high = peak + e;
    float t_pass = p->ratio2 * low - e, t_fail = p->ratio2 * high + e;
    count_above(x, p->cols, t_pass, t_fail, &maybe_above, &surely_above);
    int passed = maybe_above < p->k;
    p->passed[i] = (uint8_t)passed;
    p->undecided[i] = (uint8_t)(!passed && surely_above < p->k);
    if (!passed) {
        p->best[i] = peak;
        p->cell[i] = c;
        return;
    }
    /* the best in float32 of the cells that can reach at_peak: S' >= at_peak - e */
    float reach = at_peak - e, top = at_peak;
    int64_t first = c, full = p->cols - p->cols % BLOCK;
    for (int64_t b = 0; b < p->cols; b += BLOCK) {
        int64_t end = b < full ? b + BLOCK : p->cols, any = 0;
        for (int64_t j = b; j < end; ++j) any += bf16_to_float(x[j]) >= reach;
        for (int64_t j = b; any && j < end; ++j) {
            if (bf16_to_float(x[j]) < reach || j == c) continue;
            float v = dot(r, p->q + j * p->ldq, p->channels);
            if (v > top || (v == top && j < first)) {
                top = v;
                first = j;
            }
        }
    }
    p->best[i] = top;
    p->cell[i] = first;
}

typedef struct {
    const Pass *pass;
    RowFn fn;
    int64_t begin, end;
} Chunk;

static void *run_chunk(void *arg) {
    const Chunk *chunk = (const Chunk *)arg;
    for (int64_t i = chunk->begin; i < chunk->end; ++i) chunk->fn(chunk->pass, i);
    return NULL;
}

/* Rows split in contiguous chunks over `threads` threads (the caller's among them). */
static void run_rows(const Pass *p, RowFn fn, int64_t rows, int threads) {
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
        chunks[t] = (Chunk){p, fn, begin, end};
    }
    for (int t = 1; t < threads; ++t)
        created[t] = pthread_create(&ids[t], NULL, run_chunk, &chunks[t]) == 0;
    run_chunk(&chunks[0]);
    for (int t = 1; t < threads; ++t) {
        if (created[t])
            pthread_join(ids[t], NULL);
        else
            run_chunk(&chunks[t]); /* no thread could start: this one does the chunk */
    }
}

void dran_bf16_rows(const uint16_t *sim, int64_t rows, int64_t cols, int64_t ld, float ratio2,
                    int64_t k, float *best, int64_t *cell, uint8_t *passed, int threads) {
    Pass p = {.sim = sim, .ld = ld, .cols = cols, .k = k, .ratio2 = ratio2,
              .best = best, .cell = cell, .passed = passed};
    run_rows(&p, bf16_row, rows, threads);
}

void dran_screen_rows(const uint16_t *sim, int64_t rows, int64_t cols, int64_t ld, float ratio2,
                      int64_t k, const float *r, int64_t ldr, const float *q, int64_t ldq,
                      int64_t channels, const float *err, float *best, int64_t *cell,
                      uint8_t *passed, uint8_t *undecided, int threads) {
    Pass p = {.sim = sim, .ld = ld, .cols = cols, .k = k, .ratio2 = ratio2, .r = r, .q = q,
              .err = err, .ldr = ldr, .ldq = ldq, .channels = channels, .best = best,
              .cell = cell, .passed = passed, .undecided = undecided};
    run_rows(&p, screen_row, rows, threads);
}
