/*
 * test_vectors.c - checks bodycap_wire.c against the golden vectors in tests/vectors/.
 *
 * usage: test_vectors INPUTS.txt VECTOR_DIR
 *
 * INPUTS.txt is plain text written by tests/test_c_encoder.py from the vectors' JSON (so this
 * program needs no JSON parser):
 *     bodycap-wire-vectors 1
 *     vector NAME CLOCK_ID SEQ COUNT HAS_MAG
 *     T_US GX GY GZ AX AY AZ [MX MY MZ]     one line per sample; floats as 8 hex digits (bits)
 *     ...
 *     end
 * Each batch is encoded and compared byte for byte with VECTOR_DIR/NAME.bin.  It also checks
 * the CRC-32 check value, the streaming writer and the error codes.  Exit status 0 = all passed.
 */
#include "bodycap_wire.h"

#include <inttypes.h>
#include <stdio.h>
#include <string.h>

static bodycap_sample samples[BODYCAP_WIRE_MAX_SAMPLES];
static uint8_t encoded[BODYCAP_WIRE_MAX_SIZE];
static uint8_t expected[BODYCAP_WIRE_MAX_SIZE + 1];
static int failures = 0;

static void fail(const char *what, const char *detail)
{
    printf("FAIL %s: %s\n", what, detail);
    failures++;
}

static float from_bits(uint32_t bits)
{
    float f;
    memcpy(&f, &bits, sizeof f);
    return f;
}

static int read_floats(FILE *in, float *out, int n)
{
    int i;
    for (i = 0; i < n; ++i) {
        uint32_t bits;
        if (fscanf(in, "%" SCNx32, &bits) != 1) {
            return 0;
        }
        out[i] = from_bits(bits);
    }
    return 1;
}

static long read_file(const char *path, uint8_t *buf, size_t capacity)
{
    FILE *f = fopen(path, "rb");
    size_t n;
    if (f == NULL) {
        return -1;
    }
    n = fread(buf, 1, capacity, f);
    fclose(f);
    return (long)n;
}

static void check_vector(const char *dir, const char *name, uint32_t clock_id, uint64_t seq,
                         size_t count, int has_mag)
{
    char path[4096];
    size_t length = 0, i;
    long got;
    int rc = bodycap_encode_batch(encoded, sizeof encoded, clock_id, seq, samples, count, has_mag,
                                  &length);
    if (rc != BODYCAP_WIRE_OK) {
        fail(name, "encode returned an error");
        return;
    }
    if ((size_t)snprintf(path, sizeof path, "%s/%s.bin", dir, name) >= sizeof path) {
        fail(name, "path too long");
        return;
    }
    got = read_file(path, expected, sizeof expected);
    if (got < 0) {
        fail(name, "cannot read the .bin file");
        return;
    }
    if ((size_t)got != length) {
        printf("FAIL %s: encoded %lu bytes, the vector has %ld\n", name, (unsigned long)length, got);
        failures++;
        return;
    }
    for (i = 0; i < length; ++i) {
        if (encoded[i] != expected[i]) {
            printf("FAIL %s: byte %lu is 0x%02x, the vector has 0x%02x\n", name, (unsigned long)i,
                   encoded[i], expected[i]);
            failures++;
            return;
        }
    }
    printf("ok %s (%lu bytes)\n", name, (unsigned long)length);
}

static int run_vectors(const char *inputs, const char *dir)
{
    FILE *in = fopen(inputs, "r");
    char word[32], name[128];
    int format = 0, vectors = 0;
    if (in == NULL) {
        fail(inputs, "cannot open");
        return 0;
    }
    if (fscanf(in, "%31s %d", word, &format) != 2 || strcmp(word, "bodycap-wire-vectors") != 0 ||
        format != 1) {
        fail(inputs, "not a bodycap-wire-vectors 1 file");
        fclose(in);
        return 0;
    }
    while (fscanf(in, "%31s", word) == 1) {
        uint32_t clock_id;
        uint64_t seq;
        unsigned long count, i;
        int has_mag;
        if (strcmp(word, "end") == 0) {
            break;
        }
        if (strcmp(word, "vector") != 0 ||
            fscanf(in, "%127s %" SCNu32 " %" SCNu64 " %lu %d", name, &clock_id, &seq, &count,
                   &has_mag) != 5 ||
            count == 0 || count > BODYCAP_WIRE_MAX_SAMPLES) {
            fail(inputs, "malformed vector line");
            break;
        }
        for (i = 0; i < count; ++i) {
            bodycap_sample *s = &samples[i];
            if (fscanf(in, "%" SCNd64, &s->t_us) != 1 || !read_floats(in, s->gyr, 3) ||
                !read_floats(in, s->acc, 3) || (has_mag && !read_floats(in, s->mag, 3))) {
                fail(name, "malformed sample line");
                fclose(in);
                return vectors;
            }
        }
        check_vector(dir, name, clock_id, seq, (size_t)count, has_mag);
        vectors++;
    }
    fclose(in);
    return vectors;
}

static void check_crc_and_writer(void)
{
    static const uint8_t check[] = "123456789";
    const float gyr[3] = {1.0f, 2.0f, 3.0f}, acc[3] = {0.0f, 0.0f, 9.81f};
    bodycap_writer w;
    uint8_t small[BODYCAP_WIRE_SIZE(2, 0)];
    size_t length = 0, i;
    int rc, failures_before = failures;

    if (bodycap_crc32(0, check, 9) != 0xCBF43926u) {
        fail("crc32", "check value of \"123456789\" is not 0xCBF43926");
    }
    if (bodycap_crc32(bodycap_crc32(0, check, 4), check + 4, 5) != 0xCBF43926u) {
        fail("crc32", "chained calls differ from one call");
    }

    /* a NULL mag with has_mag set writes the all-NaN "no reading" row */
    bodycap_writer_begin(&w, encoded, sizeof encoded, 5, 9, 1);
    bodycap_writer_add(&w, 100, gyr, acc, NULL);
    if (bodycap_writer_finish(&w, &length) != BODYCAP_WIRE_OK || length != BODYCAP_WIRE_SIZE(1, 1)) {
        fail("writer", "one-sample batch with NULL mag");
    }
    for (i = 0; i < 12; i += 4) {
        if (encoded[52 + i] != 0x00 || encoded[54 + i] != 0xC0 || encoded[55 + i] != 0x7F) {
            fail("writer", "NULL mag is not written as quiet NaN");
            break;
        }
    }

    /* errors */
    if (bodycap_writer_begin(&w, encoded, sizeof encoded, 1, 0, 0) != BODYCAP_WIRE_OK ||
        bodycap_writer_finish(&w, &length) != BODYCAP_WIRE_E_COUNT) {
        fail("writer", "an empty batch must give E_COUNT");
    }
    if (bodycap_writer_add(NULL, 0, gyr, acc, NULL) != BODYCAP_WIRE_E_ARG) {
        fail("writer", "NULL writer must give E_ARG");
    }
    if (bodycap_writer_begin(&w, small, 10, 1, 0, 0) != BODYCAP_WIRE_E_SPACE) {
        fail("writer", "a buffer smaller than one sample must give E_SPACE");
    }
    bodycap_writer_begin(&w, small, sizeof small, 1, 0, 0);
    bodycap_writer_add(&w, 0, gyr, acc, NULL);
    bodycap_writer_add(&w, 1, gyr, acc, NULL);
    if (bodycap_writer_add(&w, 2, gyr, acc, NULL) != BODYCAP_WIRE_E_SPACE) {
        fail("writer", "overflowing the buffer must give E_SPACE");
    }
    if (bodycap_writer_finish(&w, &length) != BODYCAP_WIRE_OK || length != sizeof small) {
        fail("writer", "a full buffer must still finish");
    }
    if (bodycap_writer_add(&w, 3, gyr, acc, NULL) != BODYCAP_WIRE_E_STATE) {
        fail("writer", "adding after finish must give E_STATE");
    }
    rc = bodycap_writer_begin(&w, encoded, sizeof encoded, 1, 0, 0);
    for (i = 0; rc == BODYCAP_WIRE_OK && i < BODYCAP_WIRE_MAX_SAMPLES; ++i) {
        rc = bodycap_writer_add(&w, (int64_t)i, gyr, acc, NULL);
    }
    if (rc != BODYCAP_WIRE_OK || bodycap_writer_add(&w, 2000, gyr, acc, NULL) != BODYCAP_WIRE_E_COUNT) {
        fail("writer", "sample 1025 must give E_COUNT");
    }
    if (bodycap_encode_batch(encoded, sizeof encoded, 1, 0, samples, 0, 0, &length) !=
            BODYCAP_WIRE_E_COUNT ||
        bodycap_encode_batch(encoded, 40, 1, 0, samples, 2, 0, &length) != BODYCAP_WIRE_E_SPACE) {
        fail("encode", "count 0 / small buffer must be refused");
    }
    if (failures == failures_before) {
        printf("ok crc32, writer and error codes\n");
    }
}

int main(int argc, char **argv)
{
    int vectors;
    if (argc != 3) {
        fprintf(stderr, "usage: %s INPUTS.txt VECTOR_DIR\n", argv[0]);
        return 2;
    }
    check_crc_and_writer();
    vectors = run_vectors(argv[1], argv[2]);
    if (vectors == 0) {
        fail("vectors", "no vector was checked");
    }
    printf("%d vectors, %d failures\n", vectors, failures);
    return failures == 0 ? 0 : 1;
}
