/*
 * bodycap_node.h - portable IMU node core (C99, no OS calls, no heap).
 *
 * The core samples a sensor source at a fixed rate, keeps every sample in a bounded ring per
 * segment, cuts the rings into wire-format batches (bodycap_wire.h) with per-segment sequence
 * numbers and one node clock id, and hands them to a platform.  It owns link-loss handling:
 * while the link is down it keeps sampling into the rings, reconnects with exponential backoff,
 * and on reconnection resends every sample the rings still hold that may not have arrived
 * (docs/nodes.md, "Link loss").
 *
 * Two interfaces connect it to the world:
 *   - bodycap_source:   next() fills the next sample of each segment it carries (wire units and
 *                       axes: rad/s, m/s^2, uT, sensor frame, t_us at sampling time).
 *   - bodycap_platform: time (us, monotonic), connect, publish, liveliness, link state.
 * Memory: the caller gives the sample storage (a static array on a microcontroller); it is split
 * evenly between the segments.  Everything else lives in bodycap_node (about 3 kB).
 */
#ifndef BODYCAP_NODE_H
#define BODYCAP_NODE_H

#include <stddef.h>
#include <stdint.h>

#include "bodycap_wire.h"

#ifdef __cplusplus
extern "C" {
#endif

#ifndef BODYCAP_NODE_MAX_SEGMENTS
#define BODYCAP_NODE_MAX_SEGMENTS 32u
#endif
#ifndef BODYCAP_NODE_MAX_BATCH
#define BODYCAP_NODE_MAX_BATCH 64u /* samples per message; 64 with mag = 2840 bytes */
#endif
#define BODYCAP_NODE_NAME_MAX 64u
/* "bodycap/" suit "/imu/" segment + NUL */
#define BODYCAP_NODE_KEY_MAX (8u + BODYCAP_NODE_NAME_MAX + 6u + BODYCAP_NODE_NAME_MAX + 1u)

typedef enum {
    BODYCAP_NODE_OK = 0,
    BODYCAP_NODE_E_ARG = -10,        /* NULL pointer or missing callback */
    BODYCAP_NODE_E_SUIT = -11,       /* suit name not ^[a-z0-9_-]{1,64}$ */
    BODYCAP_NODE_E_SEGMENT = -12,    /* a segment name not ^[a-z0-9_-]{1,64}$ */
    BODYCAP_NODE_E_DUPLICATE = -13,  /* a segment listed twice */
    BODYCAP_NODE_E_SEGMENTS = -14,   /* 0 or more than BODYCAP_NODE_MAX_SEGMENTS segments */
    BODYCAP_NODE_E_RATE = -15,       /* rate not > 0 */
    BODYCAP_NODE_E_BATCH = -16,      /* batch outside 1 .. BODYCAP_NODE_MAX_BATCH */
    BODYCAP_NODE_E_STORAGE = -17,    /* storage smaller than 2 batches per segment */
    BODYCAP_NODE_END = 1             /* bodycap_node_poll: the source has ended */
} bodycap_node_status;

/* Sensor source.  next() is called once per sampling instant with the scheduled time t_us;
 * it fills out[i] for each segment i that has a new sample and sets fresh[i] to 1 (fresh[] is
 * zeroed before the call).  It may replace out[i].t_us with the hardware's own timestamp on
 * the same clock.  Returns the number of fresh samples (0 = none this time), or < 0 at the end
 * of its input. */
typedef struct {
    int (*next)(void *ctx, int64_t t_us, size_t n_segments, bodycap_sample *out, uint8_t *fresh);
    void *ctx;
} bodycap_source;

/* Platform.  publish()/liveliness() return 0 or < 0 when the link failed (publish may also
 * return > 0: "not now", the batch stays in the ring for a later poll); connect() returns 0
 * when the link is up; link_up() returns non-zero while it is (it may be NULL: publish errors
 * alone then mark the link down).  key is a NUL-terminated zenoh key expression. */
typedef struct {
    int64_t (*now_us)(void *ctx);
    int (*connect)(void *ctx);
    void (*disconnect)(void *ctx);
    int (*link_up)(void *ctx);
    int (*publish)(void *ctx, size_t segment, const char *key, const uint8_t *payload, size_t len);
    int (*liveliness)(void *ctx, size_t segment, const char *key, int alive);
    void *ctx;
} bodycap_platform;

typedef struct {
    const char *suit;
    const char *const *segments; /* n_segments names; the strings must outlive the node */
    size_t n_segments;
    double rate_hz;
    unsigned batch;              /* samples per message */
    int has_mag;
    uint32_t clock_id;           /* a new random value at every boot */
    uint64_t first_seq;          /* sequence number of each segment's first sample (usually 0) */
    int64_t resend_window_us;    /* on link loss, resend what was sent this long before it (default 1 s) */
    int64_t backoff_min_us;      /* first reconnect delay (default 100 ms), doubled per failure */
    int64_t backoff_max_us;      /* ... up to this (default 2 s) */
} bodycap_node_config;

typedef struct {
    uint64_t samples;          /* samples taken from the source */
    uint64_t batches;          /* messages published */
    uint64_t resent_samples;   /* samples published a second time after a reconnection */
    uint64_t overflow_dropped; /* samples evicted from a full ring before they were sent */
    uint64_t link_losses;      /* times the link went down */
    uint64_t connect_failures; /* failed connection attempts */
    uint64_t connects;         /* successful connections */
} bodycap_node_counters;

typedef struct {
    bodycap_sample *ring;
    uint32_t capacity;
    /* counts of samples since the start: sample n has sequence number first_seq + n (mod 2^64)
     * and lives in ring[n % capacity] while n >= head - capacity */
    uint64_t head;     /* samples stored */
    uint64_t sent;     /* samples published (the next one to publish) */
    uint64_t max_sent; /* highest `sent` reached: below it a publish is a resend */
} bodycap_node_ring;

typedef struct {
    bodycap_node_config cfg;
    bodycap_source source;
    bodycap_platform platform;
    bodycap_node_ring rings[BODYCAP_NODE_MAX_SEGMENTS];
    bodycap_sample scratch[BODYCAP_NODE_MAX_SEGMENTS];
    uint8_t fresh[BODYCAP_NODE_MAX_SEGMENTS];
    uint8_t payload[BODYCAP_WIRE_SIZE(BODYCAP_NODE_MAX_BATCH, 1)];
    char key[BODYCAP_NODE_KEY_MAX];
    int64_t period_us;
    int64_t next_sample_us;
    int64_t next_connect_us;
    int64_t backoff_us;
    int64_t lost_at_us;
    int connected;
    int ended;
    bodycap_node_counters counters;
} bodycap_node;

/* Validate cfg (names, duplicates, rate, batch, storage) and set the node up; nothing is sent
 * before the first poll.  storage holds storage_len samples shared by the segments. */
int bodycap_node_init(bodycap_node *node, const bodycap_node_config *cfg, const bodycap_source *source,
                      const bodycap_platform *platform, bodycap_sample *storage, size_t storage_len);

/* Do what is due now: sample, (re)connect, publish.  Returns BODYCAP_NODE_OK, or
 * BODYCAP_NODE_END once the source has ended and everything held was published. */
int bodycap_node_poll(bodycap_node *node);

/* Platform time at which the next poll has work to do (the next sampling instant). */
int64_t bodycap_node_next_due(const bodycap_node *node);

/* Publish what the rings hold (also partial batches), withdraw the liveliness tokens and
 * disconnect. */
void bodycap_node_stop(bodycap_node *node);

/* Samples per segment the rings hold (the outage the buffer covers is capacity / rate). */
uint32_t bodycap_node_capacity(const bodycap_node *node);

/* 0 if name matches ^[a-z0-9_-]{1,64}$. */
int bodycap_node_check_name(const char *name);

/* A short English reason for a bodycap_node_status. */
const char *bodycap_node_strerror(int status);

#ifdef __cplusplus
}
#endif

#endif /* BODYCAP_NODE_H */
