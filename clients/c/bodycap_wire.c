/*
 * bodycap_wire.c - C99 encoder for the bodycap raw sample batch (docs/wire-format.md).
 * Explicit little-endian byte writes, no allocation, no I/O, no dependency beyond <string.h>.
 */
#include "bodycap_wire.h"

#include <string.h>

/* `float` must be IEEE-754 binary32 for the bytes to mean what the format says. */
typedef char bodycap_float_is_32_bits[(sizeof(float) == 4) ? 1 : -1];

static void put_u16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)(v >> 8);
}

static void put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)((v >> 8) & 0xFFu);
    p[2] = (uint8_t)((v >> 16) & 0xFFu);
    p[3] = (uint8_t)(v >> 24);
}

static void put_u64(uint8_t *p, uint64_t v)
{
    put_u32(p, (uint32_t)(v & 0xFFFFFFFFu));
    put_u32(p + 4, (uint32_t)(v >> 32));
}

static void put_f32x3(uint8_t *p, const float v[3])
{
    int i;
    for (i = 0; i < 3; ++i) {
        uint32_t bits;
        memcpy(&bits, &v[i], sizeof bits);
        put_u32(p + 4 * i, bits);
    }
}

/* Reflected CRC-32, polynomial 0xEDB88320, four bits at a time (a 64-byte table). */
static const uint32_t crc_nibble[16] = {
    0x00000000u, 0x1db71064u, 0x3b6e20c8u, 0x26d930acu, 0x76dc4190u, 0x6b6b51f4u,
    0x4db26158u, 0x5005713cu, 0xedb88320u, 0xf00f9344u, 0xd6d6a3e8u, 0xcb61b38cu,
    0x9b64c2b0u, 0x86d3d2d4u, 0xa00ae278u, 0xbdbdf21cu};

uint32_t bodycap_crc32(uint32_t crc, const uint8_t *data, size_t len)
{
    size_t i;
    crc = ~crc;
    for (i = 0; i < len; ++i) {
        crc ^= data[i];
        crc = (crc >> 4) ^ crc_nibble[crc & 0x0Fu];
        crc = (crc >> 4) ^ crc_nibble[crc & 0x0Fu];
    }
    return ~crc;
}

int bodycap_writer_begin(bodycap_writer *w, uint8_t *buf, size_t capacity, uint32_t clock_id,
                         uint64_t seq, int has_mag)
{
    if (w == NULL || buf == NULL) {
        return BODYCAP_WIRE_E_ARG;
    }
    w->open = 0;
    if (capacity < BODYCAP_WIRE_SIZE(1, has_mag != 0)) {
        return BODYCAP_WIRE_E_SPACE;
    }
    w->buf = buf;
    w->capacity = capacity;
    w->has_mag = (uint8_t)(has_mag != 0);
    w->count = 0;
    buf[0] = 'B';
    buf[1] = 'C';
    buf[2] = 'A';
    buf[3] = 'P';
    buf[4] = (uint8_t)BODYCAP_WIRE_VERSION;
    buf[5] = (uint8_t)(w->has_mag ? BODYCAP_WIRE_FLAG_MAG : 0u);
    put_u16(buf + 6, 0);
    put_u32(buf + 8, clock_id);
    put_u64(buf + 12, seq);
    w->length = BODYCAP_WIRE_HEADER_SIZE;
    w->open = 1;
    return BODYCAP_WIRE_OK;
}

int bodycap_writer_add(bodycap_writer *w, int64_t t_us, const float gyr[3], const float acc[3],
                       const float mag[3])
{
    size_t sample_size;
    uint8_t *p;
    if (w == NULL || gyr == NULL || acc == NULL) {
        return BODYCAP_WIRE_E_ARG;
    }
    if (!w->open) {
        return BODYCAP_WIRE_E_STATE;
    }
    if (w->count >= BODYCAP_WIRE_MAX_SAMPLES) {
        return BODYCAP_WIRE_E_COUNT;
    }
    sample_size = w->has_mag ? BODYCAP_WIRE_SAMPLE_SIZE_MAG : BODYCAP_WIRE_SAMPLE_SIZE_NO_MAG;
    if (w->capacity - w->length < sample_size + BODYCAP_WIRE_CRC_SIZE) {
        return BODYCAP_WIRE_E_SPACE;
    }
    p = w->buf + w->length;
    put_u64(p, (uint64_t)t_us); /* two's complement, as the format specifies */
    put_f32x3(p + 8, gyr);
    put_f32x3(p + 20, acc);
    if (w->has_mag) {
        if (mag != NULL) {
            put_f32x3(p + 32, mag);
        } else {
            int i;
            for (i = 0; i < 3; ++i) {
                put_u32(p + 32 + 4 * i, 0x7FC00000u); /* quiet NaN: no reading */
            }
        }
    }
    w->length += sample_size;
    w->count = (uint16_t)(w->count + 1u);
    return BODYCAP_WIRE_OK;
}

int bodycap_writer_finish(bodycap_writer *w, size_t *length)
{
    if (w == NULL) {
        return BODYCAP_WIRE_E_ARG;
    }
    if (!w->open) {
        return BODYCAP_WIRE_E_STATE;
    }
    if (w->count == 0) {
        return BODYCAP_WIRE_E_COUNT;
    }
    put_u16(w->buf + 6, w->count);
    put_u32(w->buf + w->length, bodycap_crc32(0, w->buf, w->length));
    w->length += BODYCAP_WIRE_CRC_SIZE;
    w->open = 0;
    if (length != NULL) {
        *length = w->length;
    }
    return BODYCAP_WIRE_OK;
}

int bodycap_encode_batch(uint8_t *buf, size_t capacity, uint32_t clock_id, uint64_t seq,
                         const bodycap_sample *samples, size_t count, int has_mag, size_t *length)
{
    bodycap_writer w;
    size_t i;
    int rc;
    if (samples == NULL) {
        return BODYCAP_WIRE_E_ARG;
    }
    if (count == 0 || count > BODYCAP_WIRE_MAX_SAMPLES) {
        return BODYCAP_WIRE_E_COUNT;
    }
    if (capacity < BODYCAP_WIRE_SIZE(count, has_mag != 0)) {
        return BODYCAP_WIRE_E_SPACE;
    }
    rc = bodycap_writer_begin(&w, buf, capacity, clock_id, seq, has_mag);
    for (i = 0; rc == BODYCAP_WIRE_OK && i < count; ++i) {
        rc = bodycap_writer_add(&w, samples[i].t_us, samples[i].gyr, samples[i].acc, samples[i].mag);
    }
    return rc == BODYCAP_WIRE_OK ? bodycap_writer_finish(&w, length) : rc;
}
