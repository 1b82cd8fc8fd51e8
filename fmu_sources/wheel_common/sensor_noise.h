/*
 * sensor_noise.h -- the seeded sensor noise of the plants (quarter_car, wheel): splitmix64 + Box-Muller,
 * two independent N(0, 1) draws per call. The generator state is one uint64_t of the model's ModelState
 * (seeded with the Int32 seed parameter as (uint64_t)(uint32_t)seed), so FMU state get/set replays the noise.
 */
#ifndef OPTISLIP_SENSOR_NOISE_H
#define OPTISLIP_SENSOR_NOISE_H

#include <math.h>
#include <stdint.h>

#define SENSOR_NOISE_TWO_PI 6.283185307179586476925286766559

static inline uint64_t sensor_noise_splitmix64(uint64_t *s) {
    uint64_t z = (*s += UINT64_C(0x9E3779B97F4A7C15));
    z = (z ^ (z >> 30)) * UINT64_C(0xBF58476D1CE4E5B9);
    z = (z ^ (z >> 27)) * UINT64_C(0x94D049BB133111EB);
    return z ^ (z >> 31);
}

/* Two standard normal draws into out[0], out[1]. */
static inline void sensor_noise_normal_pair(uint64_t *rng, double out[2]) {
    /* uniform in (0, 1]: never log(0) */
    const double u1 = ((double)(sensor_noise_splitmix64(rng) >> 11) + 1.0) * (1.0 / 9007199254740992.0);
    const double u2 = ((double)(sensor_noise_splitmix64(rng) >> 11) + 1.0) * (1.0 / 9007199254740992.0);
    const double r = sqrt(-2.0 * log(u1));
    out[0] = r * cos(SENSOR_NOISE_TWO_PI * u2);
    out[1] = r * sin(SENSOR_NOISE_TWO_PI * u2);
}

#endif /* OPTISLIP_SENSOR_NOISE_H */
