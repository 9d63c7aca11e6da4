/*
 * bodycap_wire.h - dependency-free C99 encoder for the bodycap raw sample batch
 * (wire format version 1, docs/wire-format.md).
 *
 * For microcontroller IMU nodes: it writes into a buffer the caller owns, byte by byte in
 * little-endian order (so it works on any host byte order), and never allocates, blocks or
 * touches I/O.  It assumes IEEE-754 binary32 `float`, as every current MCU toolchain provides.
 * It is an encoder only: judging payloads is the server's job (server/wire.py).
 *
 * Two ways to use it:
 *   - whole batch:   bodycap_encode_batch(buf, sizeof buf, clock_id, seq, samples, n, has_mag, &len)
 *   - streaming:     bodycap_writer_begin(...); bodycap_writer_add(...) per sample as it is read;
 *                    bodycap_writer_finish(&w, &len)  -- no sample array needed.
 * All functions return BODYCAP_WIRE_OK (0) or a negative bodycap_wire_status.
 */
#ifndef BODYCAP_WIRE_H
#define BODYCAP_WIRE_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define BODYCAP_WIRE_VERSION 1u
#define BODYCAP_WIRE_FLAG_MAG 0x01u
#define BODYCAP_WIRE_HEADER_SIZE 20u
#define BODYCAP_WIRE_CRC_SIZE 4u
#define BODYCAP_WIRE_SAMPLE_SIZE_MAG 44u
#define BODYCAP_WIRE_SAMPLE_SIZE_NO_MAG 32u
#define BODYCAP_WIRE_MAX_SAMPLES 1024u

/* Bytes needed for a batch of `count` samples; has_mag is 0 or 1. */
#define BODYCAP_WIRE_SIZE(count, has_mag)                                            \
    (BODYCAP_WIRE_HEADER_SIZE + BODYCAP_WIRE_CRC_SIZE +                              \
     (size_t)(count) * ((has_mag) ? BODYCAP_WIRE_SAMPLE_SIZE_MAG : BODYCAP_WIRE_SAMPLE_SIZE_NO_MAG))
#define BODYCAP_WIRE_MAX_SIZE BODYCAP_WIRE_SIZE(BODYCAP_WIRE_MAX_SAMPLES, 1)

typedef enum {
    BODYCAP_WIRE_OK = 0,
    BODYCAP_WIRE_E_ARG = -1,   /* NULL pointer where one is required */
    BODYCAP_WIRE_E_COUNT = -2, /* batch would hold 0 or more than BODYCAP_WIRE_MAX_SAMPLES samples */
    BODYCAP_WIRE_E_SPACE = -3, /* the caller's buffer is too small */
    BODYCAP_WIRE_E_STATE = -4  /* writer used before begin or after finish */
} bodycap_wire_status;

typedef struct {
    int64_t t_us;  /* microseconds on the node's clock, strictly increasing */
    float gyr[3];  /* rad/s */
    float acc[3];  /* m/s^2 */
    float mag[3];  /* uT; all NaN = no reading for this sample; ignored when has_mag is 0 */
} bodycap_sample;

typedef struct {
    uint8_t *buf;
    size_t capacity;
    size_t length;  /* bytes written so far */
    uint16_t count; /* samples added so far */
    uint8_t has_mag;
    uint8_t open;   /* 1 between begin and finish */
} bodycap_writer;

/* Start a batch: writes the header (count is filled in by finish). */
int bodycap_writer_begin(bodycap_writer *w, uint8_t *buf, size_t capacity, uint32_t clock_id,
                         uint64_t seq, int has_mag);

/* Append one sample. mag may be NULL: with has_mag set, an all-NaN row ("no reading") is written. */
int bodycap_writer_add(bodycap_writer *w, int64_t t_us, const float gyr[3], const float acc[3],
                       const float mag[3]);

/* Fill in the count, append the CRC-32; *length (if not NULL) gets the payload size. */
int bodycap_writer_finish(bodycap_writer *w, size_t *length);

/* Encode `count` samples in one call. */
int bodycap_encode_batch(uint8_t *buf, size_t capacity, uint32_t clock_id, uint64_t seq,
                         const bodycap_sample *samples, size_t count, int has_mag, size_t *length);

/* CRC-32 (zlib/IEEE 802.3): start with crc = 0; chain calls to extend. */
uint32_t bodycap_crc32(uint32_t crc, const uint8_t *data, size_t len);

#ifdef __cplusplus
}
#endif

#endif /* BODYCAP_WIRE_H */
