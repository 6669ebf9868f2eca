/* bf16 <-> fp32 for the kernels of rugbot.native (shared by dropout.c and lstm.c). */
#ifndef RB_BF16_H
#define RB_BF16_H
#include <stdint.h>
#include <string.h>

static inline float bf2f(uint16_t h) { uint32_t u = (uint32_t)h << 16; float f; memcpy(&f, &u, 4); return f; }
static inline uint16_t f2bf(float f) {                               /* branch-free, so loops vectorise */
    uint32_t u; memcpy(&u, &f, 4);
    uint32_t r = (u + 0x7FFFu + ((u >> 16) & 1u)) >> 16;
    return (u & 0x7FFFFFFFu) > 0x7F800000u ? (uint16_t)0x7FC0 : (uint16_t)r;   /* NaN, as torch's */
}
static inline float f32id(float f) { return f; }
#endif
