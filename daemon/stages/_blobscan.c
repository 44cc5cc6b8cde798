/* _blobscan: the marker detector's passes over a camera frame (see daemon/stages/detect.py).
 *
 * scan(pixels, threshold, keep=None) -> bytes
 *
 * One pass over an (H, W) uint8 image, reading each pixel once. Dark stretches are skipped 64 bytes at a time (their
 * bytewise maximum in four SSE2 registers, compared with the threshold; without SSE2, the bitwise OR of 8 words,
 * tested for a byte above the threshold by word arithmetic), and the runs of pixels brighter
 * than the threshold on each row are joined to the runs they touch on the row above (8-connectivity: overlapping or
 * diagonal neighbours) by union-find, so that a blob whose branches meet only further down (a U, a ring) is one.
 * Each blob accumulates, exactly in 64-bit integers about a local origin, the weighted moments Σw, Σw·u, Σw·v,
 * Σw·u², Σw·v², Σw·u·v of its pixels (w = I − threshold), its pixel count and its bounding box. Pixels where `keep`
 * is 0 (static reflections) are dark. The interpreter lock is released for the whole pass, so camera threads detect
 * at the same time.
 *
 * The result is N records of RECORD_FIELDS float64, one per blob in the order their first pixel is met (row by row):
 * the intensity-weighted centroid u, v (px; pixel centres at integer coordinates), the pixel count, the weighted
 * central second moments uu, vv, uv (px²), the bounding box x0, y0, x1, y1 (px, ends exclusive) and 1.0 where the
 * blob touches the image border (else 0.0).
 *
 * split(pixels, threshold, boxes, centres, angles, keep=None) -> bytes
 *
 * Each of K merged blobs (two markers seen as one) cut in two across its long axis: the pixels of its box brighter
 * than the threshold and kept, weighing w = I − threshold as in scan, are read once, projected on the axis at its
 * angle through its centroid and sorted by that position (a stable merge sort); of the cuts between consecutive
 * distinct positions, the one with the largest between-halves variance W₁·W₂·(m₂ − m₁)² is the exact weighted
 * 2-means of the positions. The result is 2K records of HALF_FIELDS float64: the K halves on the positive side of
 * the axis, then the K others, each its weighted centroid u, v (px) and its pixel count. Without the interpreter
 * lock too.
 *
 * detect(pixels, threshold, min_diameter, max_diameter, min_roundness, min_split_roundness, keep=None) -> bytes
 *
 * A frame's centroids in one call, the interpreter lock released once: scan's pass, then for each blob the roundness
 * √(λ₂/λ₁) of its second moments (0 for a single pixel) and its diameter √(4·area/π). Blobs outside the diameters,
 * or less round than min_split_roundness, are dropped. Of the others, one that touches the border (flagged EDGE) or
 * is at least min_roundness round is one marker; the rest are two merged markers, cut as split cuts them, across the
 * long axis ½·atan2(2·uv, uu − vv) (both halves flagged SPLIT). The result is N centroids, field after field: u, v
 * (N × 2 float64, px), the pixel count (N float64), the diameter (N float64, px), the roundness (N float64; a half
 * has its blob's) and the flags (N uint8); the markers in scan's order first, then the merged blobs' halves on the
 * positive side of the axis, then their other halves.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <string.h>
#ifdef __SSE2__
#include <emmintrin.h>
#endif

#include "../core/_module.h"

#define RECORD_FIELDS 11
#define HALF_FIELDS 3
#define CENTROID_BYTES (5 * sizeof(double) + 1) /* detect's u, v, area, diameter, roundness, flags */
#define EDGE 1                                  /* detect's flags, as mocapd.daemon.stages.detect.Flag */
#define SPLIT 2

typedef struct {
    int64_t s0, su, sv, suu, svv, suv; /* Σw, Σw·du, Σw·dv, Σw·du², Σw·dv², Σw·du·dv with du = u − ou, dv = v − ov */
    int64_t count;                     /* pixels */
    int32_t ou, ov;                    /* the local origin: the blob's first pixel */
    int32_t x0, y0, x1, y1;            /* bounding box, ends exclusive */
    int32_t parent;                    /* union-find: itself for a blob's root */
} Blob;

typedef struct {
    int32_t start, end, label; /* [start, end) on its row; label: a blob, not necessarily its root */
} Run;

typedef struct {
    Blob *blob;
    int32_t n, capacity;
} Blobs;

/* ---- bright bytes, 8 at a time ----------------------------------------------------------------------------------- */

#define ONES UINT64_C(0x0101010101010101)
#define HIGH UINT64_C(0x8080808080808080)
#define LOW7 UINT64_C(0x7f7f7f7f7f7f7f7f)

/* For a threshold t in [0, 254], the high bit of each byte of above(x) is set where that byte of x is > t, exactly:
 * the low 7 bits plus `add` carry into the high bit when they exceed t (t < 128), or t − 128 (t >= 128, where the
 * byte's own high bit must also be set). No byte's sum exceeds 254, so nothing carries into the next byte. */
typedef struct {
    uint64_t add, or_high, and_high;
} Above;

static Above above_init(int t)
{
    Above a;
    if (t < 128) {
        a.add = (uint64_t)(127 - t) * ONES;
        a.or_high = HIGH; /* a byte >= 128 is above t */
        a.and_high = HIGH;
    } else {
        a.add = (uint64_t)(255 - t) * ONES;
        a.or_high = 0;
        a.and_high = 0; /* a byte < 128 is not */
    }
    return a;
}

static inline uint64_t above(uint64_t x, const Above *a)
{
    return ((((x & LOW7) + a->add) | (x & a->or_high)) & (x | a->and_high)) & HIGH;
}

/* The index of the first byte in memory order whose high bit is set in m (m != 0). */
static inline Py_ssize_t first_byte(uint64_t m)
{
#if defined(__GNUC__) || defined(__clang__)
#if defined(__BYTE_ORDER__) && __BYTE_ORDER__ == __ORDER_BIG_ENDIAN__
    return __builtin_clzll(m) >> 3;
#else
    return __builtin_ctzll(m) >> 3;
#endif
#else
    unsigned char bytes[8];
    Py_ssize_t i = 0;
    memcpy(bytes, &m, 8);
    while (!bytes[i])
        i++;
    return i;
#endif
}

/* The first x' >= x on the row with a pixel above the threshold, or w. */
static inline Py_ssize_t next_bright(const uint8_t *row, Py_ssize_t step, Py_ssize_t x, Py_ssize_t w, int t,
                                     const Above *a)
{
    if (step == 1) {
#ifdef __SSE2__
        /* 64 bytes at a time in four 16-byte registers (SSE2, which every x86-64 has): their bytewise maximum is
         * at most t, exactly, unless one of them is above it; then the word loop below finds which, within them. */
        const __m128i tv = _mm_set1_epi8((char)t);
        for (; x + 64 <= w; x += 64) {
            const __m128i *p = (const __m128i *)(row + x);
            const __m128i m = _mm_max_epu8(_mm_max_epu8(_mm_loadu_si128(p), _mm_loadu_si128(p + 1)),
                                           _mm_max_epu8(_mm_loadu_si128(p + 2), _mm_loadu_si128(p + 3)));
            if (_mm_movemask_epi8(_mm_cmpeq_epi8(_mm_max_epu8(m, tv), tv)) != 0xFFFF)
                break;
        }
#else
        while (x + 64 <= w) {
            uint64_t q[8];
            memcpy(q, row + x, 64);
            /* No byte of the block is above t unless one of their bitwise OR is (the OR is at least each of them):
             * one test for 64 bytes, almost always negative. */
            if (!above(q[0] | q[1] | q[2] | q[3] | q[4] | q[5] | q[6] | q[7], a)) {
                x += 64;
                continue;
            }
            for (int i = 0; i < 8; i++, x += 8) {
                const uint64_t m = above(q[i], a);
                if (m)
                    return x + first_byte(m);
            }
        }
#endif
        for (; x + 8 <= w; x += 8) {
            uint64_t word, m;
            memcpy(&word, row + x, 8);
            m = above(word, a);
            if (m)
                return x + first_byte(m);
        }
    }
    for (; x < w; x++)
        if (row[x * step] > t)
            return x;
    return w;
}

/* ---- blobs ------------------------------------------------------------------------------------------------------- */

static int32_t find(Blob *b, int32_t i)
{
    while (b[i].parent != i) {
        b[i].parent = b[b[i].parent].parent; /* path halving */
        i = b[i].parent;
    }
    return i;
}

/* Blob `from` joins blob `into` (both roots): its moments moved to into's origin, exactly. */
static void merge(Blob *into, Blob *from)
{
    const int64_t du = (int64_t)from->ou - into->ou, dv = (int64_t)from->ov - into->ov, s0 = from->s0;
    into->suu += from->suu + 2 * du * from->su + du * du * s0;
    into->svv += from->svv + 2 * dv * from->sv + dv * dv * s0;
    into->suv += from->suv + du * from->sv + dv * from->su + du * dv * s0;
    into->su += from->su + du * s0;
    into->sv += from->sv + dv * s0;
    into->s0 += s0;
    into->count += from->count;
    if (from->x0 < into->x0)
        into->x0 = from->x0;
    if (from->y0 < into->y0)
        into->y0 = from->y0;
    if (from->x1 > into->x1)
        into->x1 = from->x1;
    if (from->y1 > into->y1)
        into->y1 = from->y1;
}

/* The two roots made one: the older (lower label) stays the root. */
static int32_t unite(Blob *b, int32_t r, int32_t s)
{
    if (s < r) {
        int32_t tmp = r;
        r = s;
        s = tmp;
    }
    merge(&b[r], &b[s]);
    b[s].parent = r;
    return r;
}

/* A new blob with its origin at (u, v); -1 when out of memory. Called without the interpreter lock. */
static int32_t new_blob(Blobs *blobs, int32_t u, int32_t v)
{
    Blob *b;
    if (blobs->n == blobs->capacity) {
        int32_t capacity = blobs->capacity * 2;
        Blob *grown = PyMem_RawRealloc(blobs->blob, (size_t)capacity * sizeof(Blob));
        if (grown == NULL)
            return -1;
        blobs->blob = grown;
        blobs->capacity = capacity;
    }
    b = &blobs->blob[blobs->n];
    memset(b, 0, sizeof(*b));
    b->ou = b->x0 = b->x1 = u;
    b->ov = b->y0 = v;
    b->y1 = v + 1;
    b->parent = blobs->n;
    return blobs->n++;
}

/* The pass itself; 0, or -1 when out of memory. `runs` holds two rows' runs, (w + 1) / 2 + 1 each. Called without the
 * interpreter lock. */
static int scan_image(const uint8_t *pixels, Py_ssize_t h, Py_ssize_t w, Py_ssize_t row_step, Py_ssize_t col_step,
                      const uint8_t *keep, Py_ssize_t keep_row_step, Py_ssize_t keep_col_step, int t, Blobs *blobs,
                      Run *runs)
{
    const Above a = above_init(t);
    const Py_ssize_t row_runs = (w + 1) / 2 + 1;
    Run *prev = runs, *cur = runs + row_runs;
    Py_ssize_t n_prev = 0;

    for (Py_ssize_t y = 0; y < h; y++) {
        const uint8_t *row = pixels + y * row_step;
        const uint8_t *keep_row = keep ? keep + y * keep_row_step : NULL;
        Py_ssize_t n_cur = 0, j = 0, x = 0;
        for (;;) {
            Py_ssize_t start;
            int64_t r0 = 0, r1 = 0, r2 = 0, k = 0;
            int32_t label = -1;
            Blob *b;
            x = next_bright(row, col_step, x, w, t, &a);
            if (x >= w)
                break;
            if (keep_row && !keep_row[x * keep_col_step]) {
                x++;
                continue;
            }
            start = x;
            do { /* the run: moments about its first pixel */
                const int64_t weight = (int64_t)row[x * col_step] - t;
                r0 += weight;
                r1 += weight * k;
                r2 += weight * k * k;
                k++;
                x++;
            } while (x < w && row[x * col_step] > t && !(keep_row && !keep_row[x * keep_col_step]));

            /* The runs above that touch [start, x), diagonals included: prev.start <= x and start <= prev.end. */
            while (j < n_prev && prev[j].end < start)
                j++;
            for (Py_ssize_t i = j; i < n_prev && prev[i].start <= x; i++) {
                const int32_t root = find(blobs->blob, prev[i].label);
                if (label < 0)
                    label = root;
                else if (root != label)
                    label = unite(blobs->blob, label, root);
            }
            if (label < 0 && (label = new_blob(blobs, (int32_t)start, (int32_t)y)) < 0)
                return -1;

            b = &blobs->blob[label];
            {
                const int64_t du = (int64_t)start - b->ou, dv = (int64_t)y - b->ov;
                b->s0 += r0;
                b->su += r1 + du * r0;
                b->suu += r2 + 2 * du * r1 + du * du * r0;
                b->sv += dv * r0;
                b->svv += dv * dv * r0;
                b->suv += dv * (r1 + du * r0);
                b->count += k;
                if (start < b->x0)
                    b->x0 = (int32_t)start;
                if (x > b->x1)
                    b->x1 = (int32_t)x;
                b->y1 = (int32_t)y + 1;
            }
            cur[n_cur].start = (int32_t)start;
            cur[n_cur].end = (int32_t)x;
            cur[n_cur].label = label;
            n_cur++;
        }
        {
            Run *tmp = prev;
            prev = cur;
            cur = tmp;
            n_prev = n_cur;
        }
    }
    return 0;
}

/* The roots' records (see the top of this file) into out; returns how many. */
static Py_ssize_t records(const Blobs *blobs, Py_ssize_t h, Py_ssize_t w, double *out)
{
    Py_ssize_t n = 0;
    for (int32_t i = 0; i < blobs->n; i++) {
        const Blob *b = &blobs->blob[i];
        double *r = out + n * RECORD_FIELDS;
        int64_t du, dv, su, sv, suu, svv, suv;
        double s0, mu, mv;
        if (b->parent != i)
            continue;
        /* The sums moved to the box's corner (exact), then the centroid and central moments in float64. */
        du = (int64_t)b->ou - b->x0;
        dv = (int64_t)b->ov - b->y0;
        su = b->su + du * b->s0;
        sv = b->sv + dv * b->s0;
        suu = b->suu + 2 * du * b->su + du * du * b->s0;
        svv = b->svv + 2 * dv * b->sv + dv * dv * b->s0;
        suv = b->suv + du * b->sv + dv * b->su + du * dv * b->s0;
        s0 = (double)b->s0;
        mu = (double)su / s0;
        mv = (double)sv / s0;
        r[0] = b->x0 + mu;
        r[1] = b->y0 + mv;
        r[2] = (double)b->count;
        r[3] = (double)suu / s0 - mu * mu;
        r[4] = (double)svv / s0 - mv * mv;
        r[5] = (double)suv / s0 - mu * mv;
        r[6] = b->x0;
        r[7] = b->y0;
        r[8] = b->x1;
        r[9] = b->y1;
        r[10] = (b->x0 == 0 || b->y0 == 0 || b->x1 == w || b->y1 == h) ? 1.0 : 0.0;
        n++;
    }
    return n;
}

/* scan's records of the frame `pixels` (and `keep`, or NULL) into *out, allocated here (the caller frees it, even
 * on failure), and their number into *n; 0, or -1 when out of memory. Called without the interpreter lock. */
static int scan_frame(const Py_buffer *pixels, const Py_buffer *keep, int t, double **out, Py_ssize_t *n)
{
    const Py_ssize_t h = pixels->shape[0], w = pixels->shape[1];
    Blobs blobs = {NULL, 0, 64};
    Run *runs;
    int failed;

    *out = NULL;
    *n = 0;
    blobs.blob = PyMem_RawMalloc((size_t)blobs.capacity * sizeof(Blob));
    runs = PyMem_RawMalloc(2 * ((size_t)(w + 1) / 2 + 1) * sizeof(Run));
    failed = blobs.blob == NULL || runs == NULL ||
             scan_image(pixels->buf, h, w, pixels->strides[0], pixels->strides[1], keep ? keep->buf : NULL,
                        keep ? keep->strides[0] : 0, keep ? keep->strides[1] : 0, t, &blobs, runs) < 0;
    if (!failed) {
        *out = PyMem_RawMalloc(((size_t)blobs.n * RECORD_FIELDS + 1) * sizeof(double));
        failed = *out == NULL;
        if (!failed)
            *n = records(&blobs, h, w, *out);
    }
    PyMem_RawFree(runs);
    PyMem_RawFree(blobs.blob);
    return failed ? -1 : 0;
}

/* ---- the split of merged blobs ---------------------------------------------------------------------------------- */

typedef struct {
    double along;   /* px along the long axis, from the blob's centroid */
    int32_t du, dv; /* px from the box's corner */
    int32_t w;      /* I − threshold */
} Pixel;

/* p[0, n) sorted by `along`, stably (ties stay in row order): runs of 8 by insertion, then merged bottom-up between
 * p and `scratch` (n more). Returns whichever of the two holds the result. */
static Pixel *sort_along(Pixel *p, Pixel *scratch, Py_ssize_t n)
{
    Pixel *from = p, *to = scratch;
    for (Py_ssize_t lo = 0; lo < n; lo += 8) {
        const Py_ssize_t hi = lo + 8 < n ? lo + 8 : n;
        for (Py_ssize_t i = lo + 1; i < hi; i++) {
            const Pixel x = p[i];
            Py_ssize_t j = i;
            for (; j > lo && p[j - 1].along > x.along; j--)
                p[j] = p[j - 1];
            p[j] = x;
        }
    }
    for (Py_ssize_t width = 8; width < n; width *= 2) {
        Pixel *tmp;
        for (Py_ssize_t lo = 0; lo < n; lo += 2 * width) {
            const Py_ssize_t mid = lo + width < n ? lo + width : n, hi = lo + 2 * width < n ? lo + 2 * width : n;
            Py_ssize_t a = lo, b = mid, k = lo;
            while (a < mid && b < hi)
                to[k++] = from[b].along < from[a].along ? from[b++] : from[a++]; /* the left one first on a tie */
            while (a < mid)
                to[k++] = from[a++];
            while (b < hi)
                to[k++] = from[b++];
        }
        tmp = from;
        from = to;
        to = tmp;
    }
    return from;
}

/* One half's record from its sums Σw, Σw·du, Σw·dv and pixel count: u, v (px) and the count; NaN, NaN, 0 if empty. */
static void half_record(const int64_t sums[4], Py_ssize_t x0, Py_ssize_t y0, double *out)
{
    const double s0 = (double)sums[0];
    out[0] = sums[0] ? (double)x0 + (double)sums[1] / s0 : Py_NAN;
    out[1] = sums[0] ? (double)y0 + (double)sums[2] / s0 : Py_NAN;
    out[2] = (double)sums[3];
}

/* One merged blob: the pixels of its box [x0, x1) × [y0, y1) brighter than t (and kept), projected on the axis at
 * `angle` (rad) through (cu, cv) (px, from the box's corner), and cut at the exact weighted 2-means of those
 * positions. Its halves' records go to upper (the positive side) and lower. `p` and `scratch` hold the box's area.
 * Called without the interpreter lock. */
static void split_blob(const uint8_t *pixels, Py_ssize_t row_step, Py_ssize_t col_step, const uint8_t *keep,
                       Py_ssize_t keep_row_step, Py_ssize_t keep_col_step, int t, Py_ssize_t x0, Py_ssize_t y0,
                       Py_ssize_t x1, Py_ssize_t y1, double cu, double cv, double angle, Pixel *p, Pixel *scratch,
                       double *upper, double *lower)
{
    const double c = cos(angle), s = sin(angle);
    double total_w = 0, total_s = 0, low_w = 0, low_s = 0, best = -1.0;
    int64_t sums[2][4] = {{0, 0, 0, 0}, {0, 0, 0, 0}}; /* the lower half's and the upper's */
    Py_ssize_t n = 0, cut;

    for (Py_ssize_t y = y0; y < y1; y++) {
        const uint8_t *row = pixels + y * row_step;
        const uint8_t *keep_row = keep ? keep + y * keep_row_step : NULL;
        for (Py_ssize_t x = x0; x < x1; x++) {
            const int value = row[x * col_step];
            if (value <= t || (keep_row && !keep_row[x * keep_col_step]))
                continue;
            p[n].du = (int32_t)(x - x0);
            p[n].dv = (int32_t)(y - y0);
            p[n].w = value - t;
            p[n].along = ((double)p[n].du - cu) * c + ((double)p[n].dv - cv) * s;
            n++;
        }
    }
    p = sort_along(p, scratch, n);

    /* A cut after p[i] (the lower half: p[0..i]) is scored only where the next position differs, so the halves are
     * those on either side of a position; the first of the best is kept. Sums in sorted order, as cumulative sums
     * would make them. No cut (fewer than two distinct positions): all in the lower half. */
    for (Py_ssize_t i = 0; i < n; i++) {
        total_w += p[i].w;
        total_s += (double)p[i].w * p[i].along;
    }
    cut = n - 1;
    for (Py_ssize_t i = 0; i + 1 < n; i++) {
        low_w += p[i].w;
        low_s += (double)p[i].w * p[i].along;
        if (p[i + 1].along > p[i].along) {
            const double high_w = total_w - low_w, high_s = total_s - low_s;
            const double gap = high_s / high_w - low_s / low_w;
            const double between = low_w * high_w * gap * gap;
            if (between > best) {
                best = between;
                cut = i;
            }
        }
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        int64_t *h = sums[i > cut];
        h[0] += p[i].w;
        h[1] += (int64_t)p[i].w * p[i].du;
        h[2] += (int64_t)p[i].w * p[i].dv;
        h[3]++;
    }
    half_record(sums[1], x0, y0, upper);
    half_record(sums[0], x0, y0, lower);
}

/* ---- a frame's centroids ----------------------------------------------------------------------------------------- */

typedef struct {
    double min_diameter, max_diameter, min_roundness, min_split_roundness;
} Limits;

/* detect's result, field after field (see the top of this file), n centroids. */
typedef struct {
    double *uv, *area, *diameter, *roundness;
    uint8_t *flags;
} Centroids;

/* The diameter (px) of a disk of `area` px. */
static inline double diameter_of(double area)
{
    return sqrt(area * (4 / Py_MATH_PI));
}

/* √(λ₂/λ₁) of the central second moments uu, vv, uv (px²), λ = mean ± half_gap; 0 for a single pixel (no spread). */
static inline double roundness_of(double uu, double vv, double uv)
{
    const double mean = (uu + vv) / 2, half_gap = hypot((uu - vv) / 2, uv), low = mean - half_gap;
    return mean > 0 ? sqrt((low < 0 ? 0.0 : low) / (mean + half_gap)) : 0.0;
}

static void put(const Centroids *c, Py_ssize_t i, double u, double v, double area, double roundness, uint8_t flags)
{
    c->uv[2 * i] = u;
    c->uv[2 * i + 1] = v;
    c->area[i] = area;
    c->diameter[i] = diameter_of(area);
    c->roundness[i] = roundness;
    c->flags[i] = flags;
}

/* detect's centroids (see the top of this file) of the frame `pixels` (and `keep`, or NULL) into *out, allocated
 * here (the caller frees it, even on failure), and their number into *n; 0, or -1 when out of memory. Called without
 * the interpreter lock. */
static int detect_frame(const Py_buffer *pixels, const Py_buffer *keep, int t, const Limits *limits, char **out,
                        Py_ssize_t *n)
{
    double *record = NULL, *roundness = NULL;
    char *kind = NULL; /* per blob: 0 dropped, 1 one marker, 2 two merged */
    Pixel *p = NULL, *scratch = NULL;
    Py_ssize_t blobs, singles = 0, merged = 0, largest = 0, s = 0, m = 0;
    Centroids c;
    int failed = 1;

    *out = NULL;
    *n = 0;
    if (scan_frame(pixels, keep, t, &record, &blobs) < 0)
        goto done;
    roundness = PyMem_RawMalloc(((size_t)blobs + 1) * sizeof(double));
    kind = PyMem_RawMalloc((size_t)blobs + 1);
    if (roundness == NULL || kind == NULL)
        goto done;
    for (Py_ssize_t i = 0; i < blobs; i++) {
        const double *r = record + i * RECORD_FIELDS, diameter = diameter_of(r[2]);
        roundness[i] = roundness_of(r[3], r[4], r[5]);
        kind[i] = 0;
        if (diameter >= limits->min_diameter && diameter <= limits->max_diameter &&
            roundness[i] >= limits->min_split_roundness)
            kind[i] = roundness[i] >= limits->min_roundness || r[10] != 0 ? 1 : 2; /* a cut blob is not round, yet one */
        if (kind[i] == 1)
            singles++;
        if (kind[i] == 2) {
            const Py_ssize_t box = (Py_ssize_t)((r[8] - r[6]) * (r[9] - r[7]));
            merged++;
            if (box > largest)
                largest = box;
        }
    }
    *n = singles + 2 * merged;
    *out = PyMem_RawMalloc((size_t)*n * CENTROID_BYTES + 1);
    p = PyMem_RawMalloc(((size_t)largest + 1) * sizeof(Pixel));
    scratch = PyMem_RawMalloc(((size_t)largest + 1) * sizeof(Pixel));
    if (*out == NULL || p == NULL || scratch == NULL)
        goto done;
    c.uv = (double *)*out;
    c.area = c.uv + 2 * *n;
    c.diameter = c.area + *n;
    c.roundness = c.diameter + *n;
    c.flags = (uint8_t *)(c.roundness + *n);
    for (Py_ssize_t i = 0; i < blobs; i++) {
        const double *r = record + i * RECORD_FIELDS;
        const uint8_t flags = r[10] != 0 ? EDGE : 0;
        if (kind[i] == 1)
            put(&c, s++, r[0], r[1], r[2], roundness[i], flags);
        if (kind[i] == 2) {
            const Py_ssize_t x0 = (Py_ssize_t)r[6], y0 = (Py_ssize_t)r[7];
            double halves[2][HALF_FIELDS]; /* the positive side's, the other */
            split_blob(pixels->buf, pixels->strides[0], pixels->strides[1], keep ? keep->buf : NULL,
                       keep ? keep->strides[0] : 0, keep ? keep->strides[1] : 0, t, x0, y0, (Py_ssize_t)r[8],
                       (Py_ssize_t)r[9], r[0] - (double)x0, r[1] - (double)y0, 0.5 * atan2(2 * r[5], r[3] - r[4]), p,
                       scratch, halves[0], halves[1]);
            for (int side = 0; side < 2; side++)
                put(&c, singles + side * merged + m, halves[side][0], halves[side][1], halves[side][2], roundness[i],
                    flags | SPLIT);
            m++;
        }
    }
    failed = 0;
done:
    PyMem_RawFree(scratch);
    PyMem_RawFree(p);
    PyMem_RawFree(kind);
    PyMem_RawFree(roundness);
    PyMem_RawFree(record);
    return failed ? -1 : 0;
}

/* ---- the Python functions ---------------------------------------------------------------------------------------- */

/* A 2-D buffer of one-byte items of one of `formats`; 0, or -1 with an exception set (and the view released). `func`
 * names the caller in the error. */
static int get_image(PyObject *obj, Py_buffer *view, const char *func, const char *name, const char *formats)
{
    if (PyObject_GetBuffer(obj, view, PyBUF_STRIDES | PyBUF_FORMAT) < 0)
        return -1;
    if (view->ndim != 2 || view->itemsize != 1 || view->format == NULL || strlen(view->format) != 1 ||
        strchr(formats, view->format[0]) == NULL) {
        PyErr_Format(PyExc_TypeError, "%s: %s must be a 2-D array of %s, not %d-D of format '%s'", func, name,
                     formats[0] == 'B' && formats[1] == '\0' ? "uint8" : "uint8 or bool", view->ndim,
                     view->format ? view->format : "B");
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

/* The frame arguments of scan and split: the (H, W) uint8 `pixels`, a `threshold` within 0-254 and `keep`, None or
 * an (H, W) uint8 or bool array, of an image small enough for exact moments. 0, or -1 with an exception set and no
 * view held; on success the caller releases `pixels`, and `keep` where *have_keep. */
static int get_frame(const char *func, PyObject *pixels_obj, int threshold, PyObject *keep_obj, Py_buffer *pixels,
                     Py_buffer *keep, int *have_keep)
{
    *have_keep = 0;
    if (threshold < 0 || threshold > 254) {
        PyErr_Format(PyExc_ValueError, "%s: threshold must be within 0-254, not %d", func, threshold);
        return -1;
    }
    if (get_image(pixels_obj, pixels, func, "pixels", "B") < 0)
        return -1;
    if (keep_obj != Py_None) {
        if (get_image(keep_obj, keep, func, "keep", "B?") < 0)
            goto fail;
        *have_keep = 1;
        if (keep->shape[0] != pixels->shape[0] || keep->shape[1] != pixels->shape[1]) {
            PyErr_Format(PyExc_ValueError, "%s: keep is %zdx%zd px, pixels %zdx%zd", func, keep->shape[1],
                         keep->shape[0], pixels->shape[1], pixels->shape[0]);
            goto fail;
        }
    }
    {
        /* Every sum stays exact in int64 (and every coordinate in int32): 255·m²·H·W, doubled for the merges. */
        const Py_ssize_t h = pixels->shape[0], w = pixels->shape[1];
        const double m = (double)(h > w ? h : w);
        if (4.0 * 255.0 * m * m * (double)h * (double)w >= 9.2e18) {
            PyErr_Format(PyExc_ValueError, "%s: an image of %zdx%zd px is too large for exact moments", func, w, h);
            goto fail;
        }
    }
    return 0;
fail:
    if (*have_keep)
        PyBuffer_Release(keep);
    *have_keep = 0;
    PyBuffer_Release(pixels);
    return -1;
}

PyDoc_STRVAR(scan_doc,
             "scan(pixels, threshold, keep=None) -> bytes\n\n"
             "The blobs of the (H, W) uint8 image `pixels` brighter than `threshold` (0-254), 8-connected, in one "
             "pass\nwithout the interpreter lock; pixels where the (H, W) uint8 or bool array `keep` is 0 are dark. "
             "Any strides.\n\n"
             "Returns N records of 11 float64, one per blob in the order their first pixel is met: the centroid\n"
             "u, v (px) weighted by I - threshold, the pixel count, the weighted central moments uu, vv, uv (px^2),\n"
             "the bounding box x0, y0, x1, y1 (px, ends exclusive) and 1.0 where it touches the image border.");

static PyObject *scan(PyObject *module, PyObject *args, PyObject *kwargs)
{
    static char *keywords[] = {"pixels", "threshold", "keep", NULL};
    PyObject *pixels_obj, *keep_obj = Py_None, *result = NULL;
    Py_buffer pixels, keep;
    int threshold, have_keep, failed;
    Py_ssize_t n;
    double *out;
    (void)module;

    if (!PyArg_ParseTupleAndKeywords(args, kwargs, "Oi|O:scan", keywords, &pixels_obj, &threshold, &keep_obj))
        return NULL;
    if (get_frame("scan", pixels_obj, threshold, keep_obj, &pixels, &keep, &have_keep) < 0)
        return NULL;

    Py_BEGIN_ALLOW_THREADS
    failed = scan_frame(&pixels, have_keep ? &keep : NULL, threshold, &out, &n) < 0;
    Py_END_ALLOW_THREADS

    if (failed)
        PyErr_NoMemory();
    else
        result = PyBytes_FromStringAndSize((const char *)out, n * RECORD_FIELDS * (Py_ssize_t)sizeof(double));
    PyMem_RawFree(out);
    if (have_keep)
        PyBuffer_Release(&keep);
    PyBuffer_Release(&pixels);
    return result;
}

/* A float64 buffer of `ndim` dimensions (any strides), the second of `cols` items; 0, or -1 with an exception set
 * (and the view released). */
static int get_doubles(PyObject *obj, Py_buffer *view, const char *name, int ndim, Py_ssize_t cols)
{
    if (PyObject_GetBuffer(obj, view, PyBUF_STRIDES | PyBUF_FORMAT) < 0)
        return -1;
    if (view->ndim != ndim || view->format == NULL || strcmp(view->format, "d") != 0 ||
        (ndim == 2 && view->shape[1] != cols)) {
        if (ndim == 2)
            PyErr_Format(PyExc_TypeError, "split: %s must be a (K, %zd) array of float64, not %d-D of format '%s'",
                         name, cols, view->ndim, view->format ? view->format : "B");
        else
            PyErr_Format(PyExc_TypeError, "split: %s must be a (K,) array of float64, not %d-D of format '%s'", name,
                         view->ndim, view->format ? view->format : "B");
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

/* Item (i, j) of a float64 buffer from get_doubles (j = 0 for a 1-D one). */
static inline double item(const Py_buffer *view, Py_ssize_t i, Py_ssize_t j)
{
    double x;
    memcpy(&x, (const char *)view->buf + i * view->strides[0] + (view->ndim == 2 ? j * view->strides[1] : 0), sizeof x);
    return x;
}

PyDoc_STRVAR(split_doc,
             "split(pixels, threshold, boxes, centres, angles, keep=None) -> bytes\n\n"
             "Each of K merged blobs of the (H, W) uint8 image `pixels` cut in two across its long axis, without the\n"
             "interpreter lock. `boxes` (K, 4) float64: x0, y0, x1, y1 (whole px, ends exclusive, within the image),\n"
             "as scan gives them; `centres` (K, 2) float64: the blobs' centroids u, v (px); `angles` (K,) float64:\n"
             "their long axes (rad, from the u axis towards v). The pixels of a box brighter than `threshold` (0-254)\n"
             "and not where `keep` (as for scan) is 0, weighing I - threshold, are projected on the axis through the\n"
             "centroid and cut where the between-halves variance W1*W2*(m2 - m1)^2 is largest: the exact weighted\n"
             "2-means of their positions, cut only between distinct positions (the first of equal best cuts).\n\n"
             "Returns 2K records of 3 float64: the K halves on the positive side of the axis, then the K others,\n"
             "each its weighted centroid u, v (px) and its pixel count. A box with fewer than two distinct positions\n"
             "is not cut: its positive half is NaN, NaN, 0 and the other holds all its pixels (NaN, NaN, 0 if none).");

static PyObject *split(PyObject *module, PyObject *args, PyObject *kwargs)
{
    static char *keywords[] = {"pixels", "threshold", "boxes", "centres", "angles", "keep", NULL};
    PyObject *pixels_obj, *boxes_obj, *centres_obj, *angles_obj, *keep_obj = Py_None, *result = NULL;
    Py_buffer pixels, keep, boxes, centres, angles;
    int threshold, have_keep, views = 0, failed = 0;
    Py_ssize_t h, w, k, largest = 0;
    Pixel *p = NULL, *scratch = NULL;
    double *out;
    (void)module;

    if (!PyArg_ParseTupleAndKeywords(args, kwargs, "OiOOO|O:split", keywords, &pixels_obj, &threshold, &boxes_obj,
                                     &centres_obj, &angles_obj, &keep_obj))
        return NULL;
    if (get_frame("split", pixels_obj, threshold, keep_obj, &pixels, &keep, &have_keep) < 0)
        return NULL;
    if (get_doubles(boxes_obj, &boxes, "boxes", 2, 4) < 0)
        goto done;
    views++;
    if (get_doubles(centres_obj, &centres, "centres", 2, 2) < 0)
        goto done;
    views++;
    if (get_doubles(angles_obj, &angles, "angles", 1, 0) < 0)
        goto done;
    views++;
    k = boxes.shape[0];
    if (centres.shape[0] != k || angles.shape[0] != k) {
        PyErr_Format(PyExc_ValueError, "split: %zd boxes, %zd centres and %zd angles", k, centres.shape[0],
                     angles.shape[0]);
        goto done;
    }
    h = pixels.shape[0];
    w = pixels.shape[1];
    for (Py_ssize_t i = 0; i < k; i++) {
        const double x0 = item(&boxes, i, 0), y0 = item(&boxes, i, 1), x1 = item(&boxes, i, 2),
                     y1 = item(&boxes, i, 3);
        if (!(0 <= x0 && x0 <= x1 && x1 <= (double)w && 0 <= y0 && y0 <= y1 && y1 <= (double)h) ||
            x0 != floor(x0) || y0 != floor(y0) || x1 != floor(x1) || y1 != floor(y1)) {
            PyObject *box = Py_BuildValue("(dddd)", x0, y0, x1, y1);
            if (box != NULL) {
                PyErr_Format(PyExc_ValueError, "split: box %zd is %R, not whole pixels within the %zdx%zd image", i,
                             box, w, h);
                Py_DECREF(box);
            }
            goto done;
        }
        if (!isfinite(item(&centres, i, 0)) || !isfinite(item(&centres, i, 1)) || !isfinite(item(&angles, i, 0))) {
            PyErr_Format(PyExc_ValueError, "split: the centre or the angle of blob %zd is not finite", i);
            goto done;
        }
        if ((Py_ssize_t)((x1 - x0) * (y1 - y0)) > largest)
            largest = (Py_ssize_t)((x1 - x0) * (y1 - y0));
    }
    result = PyBytes_FromStringAndSize(NULL, 2 * k * HALF_FIELDS * (Py_ssize_t)sizeof(double));
    if (result == NULL)
        goto done;
    out = (double *)PyBytes_AS_STRING(result); /* not yet seen by anyone else: written without the lock */

    Py_BEGIN_ALLOW_THREADS
    p = PyMem_RawMalloc(((size_t)largest + 1) * sizeof(Pixel));
    scratch = PyMem_RawMalloc(((size_t)largest + 1) * sizeof(Pixel));
    failed = p == NULL || scratch == NULL;
    for (Py_ssize_t i = 0; i < k && !failed; i++) {
        const Py_ssize_t x0 = (Py_ssize_t)item(&boxes, i, 0), y0 = (Py_ssize_t)item(&boxes, i, 1);
        split_blob(pixels.buf, pixels.strides[0], pixels.strides[1], have_keep ? keep.buf : NULL,
                   have_keep ? keep.strides[0] : 0, have_keep ? keep.strides[1] : 0, threshold, x0, y0,
                   (Py_ssize_t)item(&boxes, i, 2), (Py_ssize_t)item(&boxes, i, 3), item(&centres, i, 0) - (double)x0,
                   item(&centres, i, 1) - (double)y0, item(&angles, i, 0), p, scratch, out + i * HALF_FIELDS,
                   out + (k + i) * HALF_FIELDS);
    }
    Py_END_ALLOW_THREADS

    if (failed) {
        Py_CLEAR(result);
        PyErr_NoMemory();
    }
done:
    PyMem_RawFree(scratch);
    PyMem_RawFree(p);
    if (views > 2)
        PyBuffer_Release(&angles);
    if (views > 1)
        PyBuffer_Release(&centres);
    if (views > 0)
        PyBuffer_Release(&boxes);
    if (have_keep)
        PyBuffer_Release(&keep);
    PyBuffer_Release(&pixels);
    return result;
}

/* A limit of detect within [lo, hi] (NaN is not); 0, or -1 with an exception set. */
static int check_limit(const char *name, double x, double lo, double hi, const char *range)
{
    PyObject *value;
    if (x >= lo && x <= hi)
        return 0;
    value = PyFloat_FromDouble(x);
    if (value != NULL) {
        PyErr_Format(PyExc_ValueError, "detect: %s must be %s, not %R", name, range, value);
        Py_DECREF(value);
    }
    return -1;
}

PyDoc_STRVAR(detect_doc,
             "detect(pixels, threshold, min_diameter, max_diameter, min_roundness, min_split_roundness, keep=None)\n"
             "-> bytes\n\n"
             "The marker centroids of the (H, W) uint8 image `pixels` in one call without the interpreter lock:\n"
             "scan's blobs (`threshold` 0-254 and `keep` as for scan), each with its roundness sqrt(l2/l1) of its\n"
             "second moments (0 for a single pixel) and its diameter sqrt(4 area / pi) (px). Blobs whose diameter\n"
             "is outside [min_diameter, max_diameter] (px, >= 0) or whose roundness is below min_split_roundness\n"
             "(0-1) are dropped; of the others, one touching the border (flag 1, EDGE) or at least min_roundness\n"
             "(0-1) round is one marker, and the rest are two merged markers, each cut in two as split cuts it\n"
             "across its long axis 0.5 atan2(2 uv, uu - vv) (flag 2, SPLIT; a half keeps its blob's roundness).\n\n"
             "Returns N centroids, field after field: u, v (N x 2 float64, px), the pixel count (N float64), the\n"
             "diameter (N float64, px), the roundness (N float64) and the flags (N uint8), 41 N bytes; the markers\n"
             "in scan's order first, then the merged blobs' halves on the positive side of the axis, then the others.");

static PyObject *detect(PyObject *module, PyObject *args, PyObject *kwargs)
{
    static char *keywords[] = {"pixels", "threshold", "min_diameter", "max_diameter", "min_roundness",
                               "min_split_roundness", "keep", NULL};
    PyObject *pixels_obj, *keep_obj = Py_None, *result = NULL;
    Py_buffer pixels, keep;
    Limits limits;
    int threshold, have_keep, failed;
    Py_ssize_t n;
    char *out;
    (void)module;

    if (!PyArg_ParseTupleAndKeywords(args, kwargs, "Oidddd|O:detect", keywords, &pixels_obj, &threshold,
                                     &limits.min_diameter, &limits.max_diameter, &limits.min_roundness,
                                     &limits.min_split_roundness, &keep_obj))
        return NULL;
    if (check_limit("min_diameter", limits.min_diameter, 0, INFINITY, "a number >= 0") < 0 ||
        check_limit("max_diameter", limits.max_diameter, 0, INFINITY, "a number >= 0") < 0 ||
        check_limit("min_roundness", limits.min_roundness, 0, 1, "within 0-1") < 0 ||
        check_limit("min_split_roundness", limits.min_split_roundness, 0, 1, "within 0-1") < 0)
        return NULL;
    if (get_frame("detect", pixels_obj, threshold, keep_obj, &pixels, &keep, &have_keep) < 0)
        return NULL;

    Py_BEGIN_ALLOW_THREADS
    failed = detect_frame(&pixels, have_keep ? &keep : NULL, threshold, &limits, &out, &n) < 0;
    Py_END_ALLOW_THREADS

    if (failed)
        PyErr_NoMemory();
    else
        result = PyBytes_FromStringAndSize(out, n * (Py_ssize_t)CENTROID_BYTES);
    PyMem_RawFree(out);
    if (have_keep)
        PyBuffer_Release(&keep);
    PyBuffer_Release(&pixels);
    return result;
}

static PyMethodDef methods[] = {
    {"scan", (PyCFunction)(void (*)(void))scan, METH_VARARGS | METH_KEYWORDS, scan_doc},
    {"split", (PyCFunction)(void (*)(void))split, METH_VARARGS | METH_KEYWORDS, split_doc},
    {"detect", (PyCFunction)(void (*)(void))detect, METH_VARARGS | METH_KEYWORDS, detect_doc},
    {NULL, NULL, 0, NULL},
};

MOCAPD_MODULE(_blobscan, "The marker detector's passes over a camera frame (daemon/stages/detect.py).")
