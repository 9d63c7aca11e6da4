/*
 * bodycap_sim.h - deterministic simulated IMU source for the node core (C99, no OS calls).
 *
 * Each segment swings about its sensor x axis, angle = A sin(2 pi f t + phase) with A, f and
 * phase fixed per segment index: the gyroscope reads the angular rate plus a constant bias,
 * the accelerometer reads gravity (+9.81 m/s^2 up) and the magnetometer the earth field
 * (20 uT north, 40 uT down) rotated into the sensor frame, each with noise from a seeded
 * xorshift generator.  The same seed, rate and segment count give the same samples bit for bit
 * on any IEEE-754 machine with the same libm.  Optional faults for tests: a NaN gyroscope or a
 * saturated accelerometer (+-16 g full scale) every Nth sample of segment 0.
 */
#ifndef BODYCAP_SIM_H
#define BODYCAP_SIM_H

#include <stddef.h>
#include <stdint.h>

#include "bodycap_wire.h"

#ifdef __cplusplus
extern "C" {
#endif

#define BODYCAP_SIM_FULL_SCALE_ACC 156.9064f /* 16 g in m/s^2 */

typedef struct {
    uint32_t seed;
    int64_t t0_us;        /* time of the first sample: motion time starts there */
    int started;
    uint32_t nan_every;   /* 0 = off */
    uint32_t saturate_every;
    uint64_t taken;
} bodycap_sim;

void bodycap_sim_init(bodycap_sim *sim, uint32_t seed);

/* bodycap_source.next for a bodycap_sim passed as ctx: every segment is fresh every call. */
int bodycap_sim_next(void *ctx, int64_t t_us, size_t n_segments, bodycap_sample *out, uint8_t *fresh);

#ifdef __cplusplus
}
#endif

#endif /* BODYCAP_SIM_H */
