/* The attention core for rugbot.models.transformer's attention="fused" (see rugbot/native/__init__.py).
 *
 * For each batch row b and head h: s = q k^T scale, p = softmax over the keys, p' = dropout(p),
 * a = p' v; q, k and v are read where the projections wrote them (the packed (B, T, 3d) in-projection,
 * or a centre query and a (B, T, 2d) key-value projection: a pointer and two strides each, in
 * elements) and a is written in the merged (B, Tq, H dh) layout, so the heads are never split or
 * merged by copies. The backward recomputes the dropout decisions from the seed and writes dq, dk,
 * dv into the same layouts as q, k, v (every element of each, so no zeroing).
 *
 * Dropout decisions are those of dropout.c: element i of the (B, H, Tq, Tk) probabilities reads
 * lane i % 4 of SplitMix64 draw i / 4 and is kept when that 16-bit lane is below thresh (rb_keep_mask
 * gives the same mask); thresh >= 65536 means no dropout. Arithmetic is fp32 whatever T is (bf16
 * inputs widened, outputs rounded to nearest even); the softmax's probabilities are kept in fp32
 * for the backward.
 *
 * Vectors are gcc's vector extension, 8 floats (AVX2's width; any target gcc or clang knows). Each
 * batch row and head's keys (forward) and values (backward) are held transposed, padded with zeros
 * to a multiple of 8 keys, so a query's scores are dh multiply-adds of vectors across keys and never
 * a horizontal sum; rows are padded with zeros to a multiple of 8 of dh (a padded term adds 0 x 0,
 * so the padding changes no result). Written as scalar loops, gcc kept the 16 keys' scores in 16
 * scalar registers (vfmadd231ss), unvectorised. The paper's shape (dh = 32, T <= 16) runs with its loop lengths known at compile time. One thread, as the engine.
 */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "bf16.h"
#include "exp.h"
#include "splitmix.h"

typedef float v8 __attribute__((vector_size(32)));

/* the largest shape (vectors of 8): up to 64 keys and dh up to 128; rugbot refuses larger ones. The
 * per-query arrays have these fixed sizes, not the call's, so gcc keeps the paper's in registers. */
#define MAXK 8
#define MAXD 16

/* the 16-bit lanes of elements base .. base + n - 1: r[i - base] is element i's (buf: n / 4 + 2) */
static inline const uint16_t *lanes(uint64_t *buf, uint64_t seed, int64_t base, int64_t n) {
    int64_t g0 = base / 4, g1 = (base + n - 1) / 4;
    for (int64_t g = g0; g <= g1; g++) buf[g - g0] = mix64(seed + (uint64_t)(g + 1) * GOLDEN);
    return (const uint16_t *)buf + (base - 4 * g0);
}

/* p[0 .. Tk) = softmax(s[0 .. Tk)) (s: the scores, kp >= Tk lanes, the rest padding) */
static inline __attribute__((always_inline)) void softmax(const float *restrict s, float *restrict p,
                                                          int64_t Tk, const int64_t kp) {
    float m = -3.0e38f, sum = 0.0f;
    for (int64_t j = 0; j < Tk; j++) m = s[j] > m ? s[j] : m;
    for (int64_t l = 0; l < kp; l++) p[l] = rb_exp((l < Tk ? s[l] : -1.0e30f) - m);   /* padding: 0 */
    for (int64_t j = 0; j < Tk; j++) sum += p[j];
    for (int64_t l = 0; l < kp; l++) p[l] = p[l] / sum;
}

/* n zeroed vectors (NULL when out of memory) */
static v8 *vectors(int64_t n) {
    v8 *p = aligned_alloc(32, (size_t)n * sizeof(v8));
    if (p) memset(p, 0, (size_t)n * sizeof(v8));
    return p;
}

#define ROW(base, b, j, bs, ts, h, dh) ((base) + (b) * (bs) + (j) * (ts) + (h) * (dh))

/* Per batch row b and head h (nd = dp / 8 vectors a row of dh, padded; nk = kp / 8 a row of keys) */
#define ATTENTION(SUF, T, LOAD, STORE)                                                                   \
static inline __attribute__((always_inline)) void                                                       \
attn_fwd_##SUF(const T *restrict q, const T *restrict k, const T *restrict v, int64_t q_bs, int64_t q_ts, \
               int64_t kv_bs, int64_t kv_ts, T *restrict out, float *restrict p_save, int64_t B, int64_t Tq, \
               int64_t Tk, int64_t H, const int64_t dh, const int64_t nd, const int64_t nk, float scale,  \
               uint64_t seed, uint32_t thresh, float dscale, v8 *restrict w, uint64_t *restrict buf) {  \
    v8 *restrict KT = w, *restrict V = KT + nd * 8 * nk;                                                    \
    float *restrict KTf = (float *)KT, *restrict Vf = (float *)V;                                       \
    for (int64_t b = 0; b < B; b++)                                                                     \
        for (int64_t h = 0; h < H; h++) {                                                               \
            for (int64_t j = 0; j < Tk; j++) {                          /* KT (dh, kp), V (Tk, dp) */   \
                const T *kj = ROW(k, b, j, kv_bs, kv_ts, h, dh), *vj = ROW(v, b, j, kv_bs, kv_ts, h, dh); \
                for (int64_t c = 0; c < dh; c++) KTf[c * nk * 8 + j] = LOAD(kj[c]);                     \
                for (int64_t c = 0; c < dh; c++) Vf[j * nd * 8 + c] = LOAD(vj[c]);                      \
            }                                                                                           \
            const int64_t base = (b * H + h) * Tq * Tk;                                                 \
            const uint16_t *r = thresh < 65536u ? lanes(buf, seed, base, Tq * Tk) : NULL;               \
            for (int64_t i = 0; i < Tq; i++) {                                                          \
                const T *qi = ROW(q, b, i, q_bs, q_ts, h, dh);                                          \
                v8 s[MAXK], o[MAXD], a0[MAXK], a1[MAXK], a2[MAXK], a3[MAXK], o0[MAXD], o1[MAXD];                       \
                float p[MAXK * 8], qp[MAXD * 8];                                                            \
                for (int64_t c = 0; c < nd * 8; c++) qp[c] = c < dh ? LOAD(qi[c]) : 0.0f;               \
                for (int64_t u = 0; u < nk; u++) a0[u] = a1[u] = a2[u] = a3[u] = (v8){0};               \
                for (int64_t u = 0; u < nd; u++) o0[u] = o1[u] = (v8){0};                               \
                for (int64_t c = 0; c < nd * 8; c += 4)         /* s = q K^T, partial sums over c % 4 */ \
                    for (int64_t u = 0; u < nk; u++) {                                                  \
                        a0[u] += qp[c] * KT[c * nk + u]; a1[u] += qp[c + 1] * KT[(c + 1) * nk + u];     \
                        a2[u] += qp[c + 2] * KT[(c + 2) * nk + u]; a3[u] += qp[c + 3] * KT[(c + 3) * nk + u]; \
                    }                                                                                   \
                for (int64_t u = 0; u < nk; u++) s[u] = ((a0[u] + a1[u]) + (a2[u] + a3[u])) * scale;    \
                softmax((const float *)s, p, Tk, nk * 8);                                               \
                for (int64_t j = 0; j < Tk; j++) {              /* o = dropout(p) V, over j % 2 */      \
                    if (p_save) p_save[base + i * Tk + j] = p[j];                                       \
                    const float pw = r ? ((uint32_t)r[i * Tk + j] < thresh ? p[j] * dscale : 0.0f) : p[j]; \
                    v8 *oj = j % 2 ? o1 : o0;                                                           \
                    for (int64_t u = 0; u < nd; u++) oj[u] += pw * V[j * nd + u];                       \
                }                                                                                       \
                for (int64_t u = 0; u < nd; u++) o[u] = o0[u] + o1[u];                                  \
                float of[MAXD * 8];                                                                       \
                memcpy(of, o, (size_t)nd * sizeof(v8));                                                               \
                T *oi = out + (b * Tq + i) * (H * dh) + h * dh;                                         \
                for (int64_t c = 0; c < dh; c++) oi[c] = STORE(of[c]);                        \
            }                                                                                           \
        }                                                                                               \
}                                                                                                       \
static inline __attribute__((always_inline)) void                                                       \
attn_bwd_##SUF(const T *restrict q, const T *restrict k, const T *restrict v, int64_t q_bs, int64_t q_ts, \
               int64_t kv_bs, int64_t kv_ts, const float *restrict p_save, const T *restrict g, T *dq,   \
               T *dk, T *dv, int64_t B, int64_t Tq, int64_t Tk, int64_t H, const int64_t dh,             \
               const int64_t nd, const int64_t nk, float scale, uint64_t seed, uint32_t thresh,          \
               float dscale, v8 *restrict w, uint64_t *restrict buf) {                                  \
    v8 *restrict K = w, *restrict VT = K + Tk * nd, *restrict dK = VT + nd * 8 * nk, *restrict dV = dK + Tk * nd; \
    float *restrict Kf = (float *)K, *restrict VTf = (float *)VT;                                       \
    for (int64_t b = 0; b < B; b++)                                                                     \
        for (int64_t h = 0; h < H; h++) {                                                               \
            for (int64_t j = 0; j < Tk; j++) {                          /* K (Tk, dp), VT (dh, kp) */   \
                const T *kj = ROW(k, b, j, kv_bs, kv_ts, h, dh), *vj = ROW(v, b, j, kv_bs, kv_ts, h, dh); \
                for (int64_t c = 0; c < dh; c++) Kf[j * nd * 8 + c] = LOAD(kj[c]);                      \
                for (int64_t c = 0; c < dh; c++) VTf[c * nk * 8 + j] = LOAD(vj[c]);                     \
                for (int64_t u = 0; u < nd; u++) { dK[j * nd + u] = (v8){0}; dV[j * nd + u] = (v8){0}; } \
            }                                                                                           \
            const int64_t base = (b * H + h) * Tq * Tk;                                                 \
            const uint16_t *r = thresh < 65536u ? lanes(buf, seed, base, Tq * Tk) : NULL;               \
            const float sc = r ? dscale : 1.0f;                                                         \
            for (int64_t i = 0; i < Tq; i++) {                                                          \
                const T *qi = ROW(q, b, i, q_bs, q_ts, h, dh), *gi = g + (b * Tq + i) * (H * dh) + h * dh; \
                v8 qr[MAXD], gr[MAXD], dqr[MAXD], gd[MAXK], a0[MAXK], a1[MAXK], a2[MAXK], a3[MAXK], d0[MAXD], d1[MAXD];     \
                float gp[MAXK * 8], gq[MAXD * 8], qq[MAXD * 8];                                               \
                for (int64_t c = 0; c < nd * 8; c++) {                                                  \
                    qq[c] = c < dh ? LOAD(qi[c]) : 0.0f; gq[c] = c < dh ? LOAD(gi[c]) : 0.0f;           \
                }                                                                                       \
                memcpy(qr, qq, (size_t)nd * sizeof(v8)); memcpy(gr, gq, (size_t)nd * sizeof(v8));                                   \
                for (int64_t u = 0; u < nk; u++) a0[u] = a1[u] = a2[u] = a3[u] = (v8){0};               \
                for (int64_t u = 0; u < nd; u++) d0[u] = d1[u] = (v8){0};                               \
                for (int64_t c = 0; c < nd * 8; c += 4)         /* gd = g V^T, partial sums over c % 4 */ \
                    for (int64_t u = 0; u < nk; u++) {                                                  \
                        a0[u] += gq[c] * VT[c * nk + u]; a1[u] += gq[c + 1] * VT[(c + 1) * nk + u];     \
                        a2[u] += gq[c + 2] * VT[(c + 2) * nk + u]; a3[u] += gq[c + 3] * VT[(c + 3) * nk + u]; \
                    }                                                                                   \
                for (int64_t u = 0; u < nk; u++) gd[u] = (a0[u] + a1[u]) + (a2[u] + a3[u]);             \
                memcpy(gp, gd, (size_t)nk * sizeof(v8));                                                              \
                const float *p = p_save + base + i * Tk;                                                \
                float t = 0.0f;                                                                         \
                for (int64_t j = 0; j < Tk; j++) {             /* through o = dropout(p) V */           \
                    const int keep = r ? (uint32_t)r[i * Tk + j] < thresh : 1;                          \
                    const float pw = keep ? p[j] * sc : 0.0f;                                           \
                    for (int64_t u = 0; u < nd; u++) dV[j * nd + u] += pw * gr[u];                      \
                    gp[j] = keep ? gp[j] * sc : 0.0f;                    /* now d loss / d p */         \
                    t += p[j] * gp[j];                                                                  \
                }                                                                                       \
                for (int64_t j = 0; j < Tk; j++) {             /* through the softmax and s = q k^T scale */ \
                    const float ds = p[j] * (gp[j] - t) * scale;                                        \
                    v8 *dj = j % 2 ? d1 : d0;                  /* dq over j % 2 */                     \
                    for (int64_t u = 0; u < nd; u++) { dj[u] += ds * K[j * nd + u]; dK[j * nd + u] += ds * qr[u]; } \
                }                                                                                       \
                for (int64_t u = 0; u < nd; u++) dqr[u] = d0[u] + d1[u];                                \
                float dqf[MAXD * 8];                                                                      \
                memcpy(dqf, dqr, (size_t)nd * sizeof(v8));                                                           \
                T *dqi = ROW(dq, b, i, q_bs, q_ts, h, dh);                                              \
                for (int64_t c = 0; c < dh; c++) dqi[c] = STORE(dqf[c]);                     \
            }                                                                                           \
            const float *dKf = (const float *)dK, *dVf = (const float *)dV;                             \
            for (int64_t j = 0; j < Tk; j++) {                                                          \
                T *dkj = ROW(dk, b, j, kv_bs, kv_ts, h, dh), *dvj = ROW(dv, b, j, kv_bs, kv_ts, h, dh);  \
                for (int64_t c = 0; c < dh; c++) { dkj[c] = STORE(dKf[j * nd * 8 + c]); dvj[c] = STORE(dVf[j * nd * 8 + c]); } \
            }                                                                                           \
        }                                                                                               \
}                                                                                                       \
/* a (B, Tq, H dh) = dropout(softmax(q k^T scale)) v; p_save (B, H, Tq, Tk) fp32 the probabilities    \
 * before dropout, or NULL. Returns 0, -1 when out of memory, -2 when the shape is too large. */                                     \
int rb_attn_fwd_##SUF(const T *q, const T *k, const T *v, int64_t q_bs, int64_t q_ts, int64_t kv_bs,    \
                      int64_t kv_ts, T *out, float *p_save, int64_t B, int64_t Tq, int64_t Tk, int64_t H, \
                      int64_t dh, float scale, uint64_t seed, uint32_t thresh, float dscale) {         \
    const int64_t nd = (dh + 7) / 8, nk = (Tk + 7) / 8;                                                 \
    if (nd > MAXD || nk > MAXK) return -2;                                                              \
    v8 *w = vectors(nd * 8 * nk + Tk * nd);                                              \
    uint64_t *buf = malloc((size_t)(Tq * Tk / 4 + 2) * sizeof(uint64_t));                               \
    if (!w || !buf) { free(w); free(buf); return -1; }                                                  \
    if (dh == 32 && nk == 2)                           /* the paper's shape: loop lengths known */     \
        attn_fwd_##SUF(q, k, v, q_bs, q_ts, kv_bs, kv_ts, out, p_save, B, Tq, Tk, H, 32, 4, 2, scale, seed, thresh, dscale, w, buf); \
    else                                                                                                \
        attn_fwd_##SUF(q, k, v, q_bs, q_ts, kv_bs, kv_ts, out, p_save, B, Tq, Tk, H, dh, nd, nk, scale, seed, thresh, dscale, w, buf); \
    free(w); free(buf);                                                                                 \
    return 0;                                                                                           \
}                                                                                                       \
/* backward: g (B, Tq, H dh) the gradient of a -> dq, dk, dv in q's and kv's layouts (they may share  \
 * one tensor, the packed projection's gradient: they write disjoint columns of it) */                \
int rb_attn_bwd_##SUF(const T *q, const T *k, const T *v, int64_t q_bs, int64_t q_ts, int64_t kv_bs,    \
                      int64_t kv_ts, const float *p_save, const T *g, T *dq, T *dk, T *dv, int64_t B,    \
                      int64_t Tq, int64_t Tk, int64_t H, int64_t dh, float scale, uint64_t seed,         \
                      uint32_t thresh, float dscale) {                                                  \
    const int64_t nd = (dh + 7) / 8, nk = (Tk + 7) / 8;                                                 \
    if (nd > MAXD || nk > MAXK) return -2;                                                              \
    v8 *w = vectors(3 * Tk * nd + nd * 8 * nk);                                               \
    uint64_t *buf = malloc((size_t)(Tq * Tk / 4 + 2) * sizeof(uint64_t));                               \
    if (!w || !buf) { free(w); free(buf); return -1; }                                                  \
    if (dh == 32 && nk == 2)                                                                            \
        attn_bwd_##SUF(q, k, v, q_bs, q_ts, kv_bs, kv_ts, p_save, g, dq, dk, dv, B, Tq, Tk, H, 32, 4, 2, scale, seed, thresh, dscale, w, buf); \
    else                                                                                                \
        attn_bwd_##SUF(q, k, v, q_bs, q_ts, kv_bs, kv_ts, p_save, g, dq, dk, dv, B, Tq, Tk, H, dh, nd, nk, scale, seed, thresh, dscale, w, buf); \
    free(w); free(buf);                                                                                 \
    return 0;                                                                                           \
}

ATTENTION(f32, float, f32id, f32id)
ATTENTION(bf16, uint16_t, bf2f, f2bf)
