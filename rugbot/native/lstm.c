/* LSTM cell kernels for rugbot.models.lstm's kernel "fused" (see rugbot/native/__init__.py).
 *
 * One call is one time step of one layer over the whole batch, after the gate pre-activations
 * z = x W_ih^T + b_ih + b_hh + h_{t-1} W_hh^T were computed by matmuls (torch's). PyTorch's
 * gate order [i f g o]:  c_t = f c_{t-1} + i g,  h_t = o tanh(c_t),  with i, f, o sigmoids and g a
 * tanh. Arithmetic is fp32 whatever T is: the activated gates, c and tanh(c) are kept in fp32
 * for the backward; h and the pre-activation gradients are T (bf16 rounded to nearest even).
 * exp is a Cephes-style polynomial, branch-free so the loops vectorise; sigmoid and tanh built
 * on it agree with torch's to about 1e-7 absolute (tests check it). One thread, as the engine.
 */
#include <stdint.h>
#include <string.h>

#include "bf16.h"
#include "exp.h"

static inline float rb_sigmoid(float x) { return 1.0f / (1.0f + rb_exp(-x)); }
static inline float rb_tanh(float x) { return 1.0f - 2.0f / (1.0f + rb_exp(2.0f * x)); }

#define CELLS(SUF, T, LOAD, STORE)                                                                      \
/* forward: z (B, 4H) pre-activations without the bias (4H, fp32: b_ih + b_hh, added here, which     \
 * spares a matmul's copy of it into every row) -> a (B, 4H) activated gates (fp32; may be z itself  \
 * when T is float), c (B, H) and tc = tanh(c) (fp32), h (B, H); c_prev zeros at t = 0 */             \
void rb_lstm_fwd_##SUF(const T *z, const float *bias, float *a, const float *c_prev, float *c, float *tc, T *h,          \
                       int64_t B, int64_t H) {                                                          \
    for (int64_t b = 0; b < B; b++) {                                                                   \
        const T *zb = z + b * 4 * H;                                                                    \
        float *ab = a + b * 4 * H;                                                                      \
        const float *cp = c_prev + b * H;                                                               \
        float *cb = c + b * H, *tb = tc + b * H;                                                        \
        T *hb = h + b * H;                                                                              \
        _Pragma("GCC ivdep")                                                                            \
        for (int64_t j = 0; j < H; j++) {                                                               \
            float i = rb_sigmoid(LOAD(zb[j]) + bias[j]), f = rb_sigmoid(LOAD(zb[H + j]) + bias[H + j]); \
            float g = rb_tanh(LOAD(zb[2 * H + j]) + bias[2 * H + j]);                                   \
            float o = rb_sigmoid(LOAD(zb[3 * H + j]) + bias[3 * H + j]);                                \
            float cn = f * cp[j] + i * g, t = rb_tanh(cn);                                \
            ab[j] = i; ab[H + j] = f; ab[2 * H + j] = g; ab[3 * H + j] = o;                             \
            cb[j] = cn; tb[j] = t; hb[j] = STORE(o * t);                                                \
        }                                                                                               \
    }                                                                                                   \
}                                                                                                       \
/* backward of one step: dh = dh_out + dh_rec (dh_rec zeros at the last step), dc (B, H) fp32 holds     \
 * the cell gradient from step t + 1 (zeros at the last) and leaves with the one for step t - 1;       \
 * dz (B, 4H) the pre-activation gradients, also summed over the batch into db (4H, fp32) */                                                         \
void rb_lstm_bwd_##SUF(const float *a, const float *c_prev, const float *tc, const T *dh_out,          \
                       const T *dh_rec, float *dc, T *dz, float *db, int64_t B, int64_t H) {                       \
    for (int64_t b = 0; b < B; b++) {                                                                   \
        const float *ab = a + b * 4 * H, *tb = tc + b * H;                                              \
        const float *cp = c_prev + b * H;                                                               \
        const T *dho = dh_out + b * H, *dhr = dh_rec + b * H;                                           \
        float *dcb = dc + b * H;                                                                        \
        T *dzb = dz + b * 4 * H;                                                                        \
        _Pragma("GCC ivdep")                                                                            \
        for (int64_t j = 0; j < H; j++) {                                                               \
            float i = ab[j], f = ab[H + j], g = ab[2 * H + j], o = ab[3 * H + j], t = tb[j];           \
            float dh = LOAD(dho[j]) + LOAD(dhr[j]);                                                      \
            float dct = dcb[j] + dh * o * (1.0f - t * t);                                               \
            float zi = dct * g * i * (1.0f - i), zf = dct * cp[j] * f * (1.0f - f);                     \
            float zg = dct * i * (1.0f - g * g), zo = dh * t * o * (1.0f - o);                          \
            dzb[j] = STORE(zi); dzb[H + j] = STORE(zf); dzb[2 * H + j] = STORE(zg); dzb[3 * H + j] = STORE(zo); \
            db[j] += zi; db[H + j] += zf; db[2 * H + j] += zg; db[3 * H + j] += zo;                     \
            dcb[j] = dct * f;                                                                           \
        }                                                                                               \
    }                                                                                                   \
}

CELLS(f32, float, f32id, f32id)
CELLS(bf16, uint16_t, bf2f, f2bf)
