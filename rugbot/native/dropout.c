/* Fused dropout kernels for rugbot.train's dropout_masks="fused" (see rugbot/native/__init__.py).
 *
 * Keep decisions: element i reads the 16-bit lane (i % 4) of SplitMix64's output number
 * i / 4 for the call's seed (Steele, Lea & Flood 2014: state_k = seed + k * golden,
 * output = mix(state_k)), and is kept when that lane is below thresh = round((1 - p) 2^16).
 * The decision is a pure function of (seed, i), so a backward pass recomputes the forward's
 * mask instead of storing it. Arithmetic is fp32; bf16 results are rounded to nearest even,
 * as torch rounds them. One thread: the paper profile trains one run per core.
 */
#include <stdint.h>
#include <string.h>

#include "bf16.h"
#include "splitmix.h"

#if __BYTE_ORDER__ != __ORDER_LITTLE_ENDIAN__
#error "the 16-bit lanes are read little-endian"
#endif

/* Blocks of BLK elements: first the block's BLK / 4 draws (a loop that vectorises), then one
 * pass that reads the draws as little-endian 16-bit lanes -- lane i % 4 of draw i / 4. */
#define BLK 2048
static inline void draws(uint64_t *buf, uint64_t seed, int64_t g0, int64_t ng) {
    for (int64_t j = 0; j < ng; j++) buf[j] = mix64(seed + (uint64_t)(g0 + j + 1) * GOLDEN);
}

/* One pass over n elements. BODY sees i (the element) and k (1 keep, 0 drop). */
#define LOOP(BODY)                                                              \
    uint64_t buf[BLK / 4];                                                      \
    for (int64_t b = 0; b < n; b += BLK) {                                      \
        int64_t len = n - b < BLK ? n - b : BLK;                                \
        draws(buf, seed, b / 4, (len + 3) / 4);                                 \
        const uint16_t *r = (const uint16_t *)buf;                              \
        for (int64_t j = 0; j < len; j++) {                                     \
            int64_t i = b + j;                                                  \
            int k = (uint32_t)r[j] < thresh;                                    \
            BODY                                                                \
        }                                                                       \
    }

#define KERNELS(SUF, T, LOAD, STORE)                                                                   \
/* y = keep ? x * scale : 0   (forward, and with the same seed the backward of plain dropout) */        \
void rb_dropout_##SUF(const T *x, T *y, int64_t n, uint64_t seed, uint32_t thresh, float scale) {      \
    LOOP(y[i] = k ? STORE(LOAD(x[i]) * scale) : STORE(0.0f);)                                          \
}                                                                                                       \
/* y = x + (keep ? f * scale : 0), rounded once */                                                     \
void rb_dropout_add_##SUF(const T *x, const T *f, T *y, int64_t n, uint64_t seed, uint32_t thresh,     \
                          float scale) {                                                                \
    LOOP(y[i] = k ? STORE(LOAD(x[i]) + LOAD(f[i]) * scale) : x[i];)                                   \
}                                                                                                       \
/* y = keep && h > 0 ? h * scale : 0   (dropout(relu(h))) */                                           \
void rb_relu_dropout_##SUF(const T *h, T *y, int64_t n, uint64_t seed, uint32_t thresh, float scale) { \
    LOOP(float v = LOAD(h[i]); y[i] = (k && v > 0.0f) ? STORE(v * scale) : STORE(0.0f);)             \
}                                                                                                       \
/* its backward from the kept output: gh = y > 0 ? g * scale : 0 */                                    \
void rb_relu_dropout_bwd_##SUF(const T *g, const T *y, T *gh, int64_t n, float scale) {               \
    for (int64_t i = 0; i < n; i++) gh[i] = LOAD(y[i]) > 0.0f ? STORE(LOAD(g[i]) * scale) : STORE(0.0f); \
}

KERNELS(f32, float, f32id, f32id)
KERNELS(bf16, uint16_t, bf2f, f2bf)

/* the keep mask itself, 0 / 1 bytes (for tests, and for reading what a seed drops) */
void rb_keep_mask(uint8_t *mask, int64_t n, uint64_t seed, uint32_t thresh) { LOOP(mask[i] = (uint8_t)k;) }

/* Layout copies for attention's head split and merge: blocks of `block` contiguous bytes.
 * gather: dst (contiguous) [i0][i1][i2][i3] = src + i0 s0 + i1 s1 + i2 s2 + i3 s3 (strides in bytes);
 * scatter: the reverse, from a contiguous src into strided dst. torch's strided copy_ moved these
 * (B, T, heads, 32) bf16 blocks at ~1.5 GB/s. */
void rb_gather_blocks(const char *src, char *dst, const int64_t *size, const int64_t *stride, int64_t block) {
    for (int64_t a = 0; a < size[0]; a++)
        for (int64_t b = 0; b < size[1]; b++)
            for (int64_t c = 0; c < size[2]; c++) {
                const char *s = src + a * stride[0] + b * stride[1] + c * stride[2];
                for (int64_t d = 0; d < size[3]; d++, dst += block) memcpy(dst, s + d * stride[3], (size_t)block);
            }
}

void rb_scatter_blocks(const char *src, char *dst, const int64_t *size, const int64_t *stride, int64_t block) {
    for (int64_t a = 0; a < size[0]; a++)
        for (int64_t b = 0; b < size[1]; b++)
            for (int64_t c = 0; c < size[2]; c++) {
                char *t = dst + a * stride[0] + b * stride[1] + c * stride[2];
                for (int64_t d = 0; d < size[3]; d++, src += block) memcpy(t + d * stride[3], src, (size_t)block);
            }
}
