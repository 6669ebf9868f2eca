/* e^x for the kernels of rugbot.native (shared by lstm.c and attention.c). */
#ifndef RB_EXP_H
#define RB_EXP_H
#include <stdint.h>
#include <string.h>

/* e^x: x = n ln2 + r, |r| <= ln2 / 2 (Cody-Waite), Cephes' degree-6 polynomial for e^r, 2^n from
 * the exponent bits; saturated after, by selects on x (a select feeding the reduction stops gcc
 * from vectorising the loop): 0 below -87.3, 3e38 above 88.3, NaN stays NaN */
static inline float rb_exp(float x) {
    float t = x * 1.44269504088896341f + 12582912.0f;        /* round to nearest: + 1.5 x 2^23 */
    float fn = t - 12582912.0f;
    uint32_t tb;
    memcpy(&tb, &t, 4);
    int32_t n = (int32_t)(tb - 0x4B400000u);
    float r = x - fn * 0.693359375f + fn * 2.12194440e-4f;
    float p = 1.9875691500e-4f;
    p = p * r + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 5.0000001201e-1f;
    p = p * r * r + r + 1.0f;
    uint32_t u = (uint32_t)(n + 127) << 23;
    float s;
    memcpy(&s, &u, 4);
    float y = p * s;
    y = x < -87.3f ? 0.0f : y;
    return x > 88.3f ? 3.0e38f : y;
}
#endif
