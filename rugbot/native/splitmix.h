/* SplitMix64 (Steele, Lea & Flood 2014) for the dropout decisions of rugbot.native (dropout.c,
 * attention.c): draw k of a seed is mix64(seed + (k + 1) * GOLDEN). */
#ifndef RB_SPLITMIX_H
#define RB_SPLITMIX_H
#include <stdint.h>

#define GOLDEN 0x9E3779B97F4A7C15ULL

static inline uint64_t mix64(uint64_t z) {
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
    return z ^ (z >> 31);
}
#endif
