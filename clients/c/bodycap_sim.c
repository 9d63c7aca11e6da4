/*
 * bodycap_sim.c - the deterministic simulated source (bodycap_sim.h).
 */
#include "bodycap_sim.h"

#include <math.h>
#include <string.h>

#define GRAVITY 9.81f
#define TWO_PI 6.28318531f

static uint32_t mix(uint32_t x)
{
    x ^= x >> 16;
    x *= 0x7feb352du;
    x ^= x >> 15;
    x *= 0x846ca68bu;
    x ^= x >> 16;
    return x;
}

/* A uniform in [-0.5, 0.5) from (seed, sample, segment, channel): no state, so order-free. */
static float uniform(uint32_t seed, uint64_t k, uint32_t seg, uint32_t ch)
{
    uint32_t h = mix(seed ^ mix((uint32_t)k ^ mix((uint32_t)(k >> 32) ^ mix(seg * 16u + ch + 1u))));
    return (float)(h >> 8) / 16777216.0f - 0.5f;
}

/* About N(0, sd^2): the sum of four uniforms has variance 1/3. */
static float noise(uint32_t seed, uint64_t k, uint32_t seg, uint32_t ch, float sd)
{
    float s = uniform(seed, k, seg, ch) + uniform(seed, k, seg, ch + 100u) + uniform(seed, k, seg, ch + 200u) +
              uniform(seed, k, seg, ch + 300u);
    return s * 1.7320508f * sd;
}

void bodycap_sim_init(bodycap_sim *sim, uint32_t seed)
{
    memset(sim, 0, sizeof *sim);
    sim->seed = seed;
}

int bodycap_sim_next(void *ctx, int64_t t_us, size_t n_segments, bodycap_sample *out, uint8_t *fresh)
{
    bodycap_sim *sim = (bodycap_sim *)ctx;
    size_t i;
    float t;
    uint64_t k;
    if (!sim->started) {
        sim->t0_us = t_us;
        sim->started = 1;
    }
    t = (float)((double)(t_us - sim->t0_us) * 1.0e-6);
    k = sim->taken++;
    for (i = 0; i < n_segments; ++i) {
        uint32_t s = (uint32_t)i;
        float amp = 0.3f + 0.05f * (float)(s % 7u);
        float freq = 0.5f + 0.1f * (float)(s % 5u);
        float phase = 0.7f * (float)s;
        float w = TWO_PI * freq;
        float th = amp * sinf(w * t + phase);
        float rate = amp * w * cosf(w * t + phase);
        float c = cosf(th), sn = sinf(th);
        float bias = 0.01f * ((float)(s % 3u) - 1.0f);
        bodycap_sample *o = &out[i];
        o->t_us = t_us;
        o->gyr[0] = rate + bias + noise(sim->seed, k, s, 0, 0.005f);
        o->gyr[1] = -bias + noise(sim->seed, k, s, 1, 0.005f);
        o->gyr[2] = 0.5f * bias + noise(sim->seed, k, s, 2, 0.005f);
        o->acc[0] = noise(sim->seed, k, s, 3, 0.03f);
        o->acc[1] = GRAVITY * sn + noise(sim->seed, k, s, 4, 0.03f);
        o->acc[2] = GRAVITY * c + noise(sim->seed, k, s, 5, 0.03f);
        /* earth field (20, 0, -40) uT in the world, seen from a frame rotated by th about x */
        o->mag[0] = 20.0f + noise(sim->seed, k, s, 6, 0.3f);
        o->mag[1] = -40.0f * sn + noise(sim->seed, k, s, 7, 0.3f);
        o->mag[2] = -40.0f * c + noise(sim->seed, k, s, 8, 0.3f);
        if (i == 0 && sim->nan_every != 0u && (k + 1u) % sim->nan_every == 0u) {
            o->gyr[0] = NAN;
        }
        if (i == 0 && sim->saturate_every != 0u && (k + 1u) % sim->saturate_every == 0u) {
            o->acc[0] = BODYCAP_SIM_FULL_SCALE_ACC;
            o->acc[1] = BODYCAP_SIM_FULL_SCALE_ACC;
            o->acc[2] = -BODYCAP_SIM_FULL_SCALE_ACC;
        }
        fresh[i] = 1;
    }
    return (int)n_segments;
}
