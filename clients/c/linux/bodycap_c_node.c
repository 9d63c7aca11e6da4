/*
 * bodycap_c_node.c - bodycap-c-node: the portable node core (bodycap_node.h) on Linux with
 * zenoh-pico in client mode (docs/nodes.md).
 *
 *   bodycap-c-node --suit S --segments a,b,... --connect ENDPOINT [--rate HZ] [--batch N]
 *                  [--duration S] [--source sim|csv:FILE|serial:DEV] [--buffer-s S]
 *                  [--clock-id N] [--first-seq N] [--samples N] [--seed N]
 *                  [--fault nan|saturate] [--no-mag] [--baud B] [--trace FILE]
 *
 * ENDPOINT is a zenoh endpoint (tcp/HOST:PORT) or record:FILE, which writes every message to
 * FILE instead (u16 key length, key, u32 payload length, payload; little-endian) for tests.
 * Prints its configuration at start and its counters ("counters k=v ...") at exit.
 * --trace FILE (benchmarks): after each message zenoh-pico accepted, one line
 * "<segment index> <seq of its first sample> <CLOCK_MONOTONIC us after the put>" in FILE.
 */
#define _POSIX_C_SOURCE 200809L

#include <errno.h>
#include <stdarg.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>
#include <zenoh-pico.h>

#include "../bodycap_node.h"
#include "../bodycap_sim.h"
#include "line_source.h"

static volatile sig_atomic_t stop_requested = 0;

static int64_t mono_us(void *ctx);

/* A message on stderr, stamped with the node's clock in seconds. */
static void note(const char *fmt, ...)
{
    va_list ap;
    fprintf(stderr, "bodycap-c-node [%.3f]: ", (double)mono_us(NULL) * 1.0e-6);
    va_start(ap, fmt);
    vfprintf(stderr, fmt, ap);
    va_end(ap);
}

static void on_signal(int sig)
{
    (void)sig;
    stop_requested = 1;
}

static int64_t mono_us(void *ctx)
{
    struct timespec ts;
    (void)ctx;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000 + ts.tv_nsec / 1000;
}

/* ---- zenoh-pico platform ------------------------------------------------------------------ */

typedef struct {
    const char *endpoint;
    z_owned_session_t session;
    int open;
    z_owned_publisher_t pub[BODYCAP_NODE_MAX_SEGMENTS];
    int has_pub[BODYCAP_NODE_MAX_SEGMENTS];
    z_owned_liveliness_token_t token[BODYCAP_NODE_MAX_SEGMENTS];
    int has_token[BODYCAP_NODE_MAX_SEGMENTS];
    unsigned failures_in_a_row;
    /* link watchdog: a liveliness query for the node's first token, every WATCH_PERIOD_US,
     * answered by the zenoh peer or router the node is connected to */
    char status_key[BODYCAP_NODE_KEY_MAX];
    volatile int64_t last_reply_us;
    volatile int64_t first_reply_us; /* first answer on this connection */
    int64_t connected_at_us;
    int64_t next_query_us;
    int server_seen;
    FILE *trace; /* --trace: one line per message put, or NULL */
} zp_link;

#define WATCH_PERIOD_US 250000
#define WATCH_SILENCE_US 3000000 /* a server that answered and then is silent this long: link down */
#define HOLD_MAX_US 2000000 /* after a reconnection, wait at most this long for an answer */
#define SETTLE_US 300000 /* after the first answer, before resending */

static void on_status_reply(z_loaned_reply_t *reply, void *ctx)
{
    zp_link *z = (zp_link *)ctx;
    (void)reply; /* any reply proves the peer is there */
    z->last_reply_us = mono_us(NULL);
    if (z->first_reply_us < z->connected_at_us) {
        z->first_reply_us = z->last_reply_us;
    }
}

/* Whether the server answered since this connection opened. */
static int zp_answered(const zp_link *z)
{
    return z->last_reply_us >= z->connected_at_us;
}

static int zp_link_up(void *ctx)
{
    zp_link *z = (zp_link *)ctx;
    int64_t now = mono_us(NULL);
    if (!z->open) {
        return 0;
    }
    if (now >= z->next_query_us) {
        z_view_keyexpr_t ke;
        z_owned_closure_reply_t cb;
        z_liveliness_get_options_t opts;
        z->next_query_us = now + WATCH_PERIOD_US;
        z_liveliness_get_options_default(&opts);
        opts.timeout_ms = 1000;
        if (z_view_keyexpr_from_str(&ke, z->status_key) == 0) {
            z_closure(&cb, on_status_reply, NULL, z);
            if (z_liveliness_get(z_loan(z->session), z_loan(ke), z_move(cb), &opts) < 0) {
                return 0;
            }
        }
    }
    if (zp_answered(z)) {
        z->server_seen = 1;
        if (now - z->last_reply_us > WATCH_SILENCE_US) {
            note("no answer on %s for 3 s: reconnecting\n", z->endpoint);
            return 0;
        }
    }
    return 1;
}

static void zp_disconnect(void *ctx)
{
    zp_link *z = (zp_link *)ctx;
    size_t i;
    for (i = 0; i < BODYCAP_NODE_MAX_SEGMENTS; ++i) {
        if (z->has_token[i]) {
            z_drop(z_move(z->token[i]));
            z->has_token[i] = 0;
        }
        if (z->has_pub[i]) {
            z_drop(z_move(z->pub[i]));
            z->has_pub[i] = 0;
        }
    }
    if (z->open) {
        z_drop(z_move(z->session));
        z->open = 0;
        note("link to %s closed\n", z->endpoint);
    }
}

static int zp_connect(void *ctx)
{
    zp_link *z = (zp_link *)ctx;
    z_owned_config_t config;
    z_result_t rc;
    z_config_default(&config);
    zp_config_insert(z_loan_mut(config), Z_CONFIG_MODE_KEY, "client");
    zp_config_insert(z_loan_mut(config), Z_CONFIG_CONNECT_KEY, z->endpoint);
    rc = z_open(&z->session, z_move(config), NULL);
    if (rc < 0) {
        z->failures_in_a_row++;
        if (z->failures_in_a_row <= 3u || z->failures_in_a_row % 10u == 0u) {
            note("cannot reach %s (zenoh-pico error %d, attempt %u): retrying with backoff\n",
                    z->endpoint, (int)rc, z->failures_in_a_row);
        }
        return -1;
    }
    z->open = 1;
    z->failures_in_a_row = 0;
    z->connected_at_us = mono_us(NULL);
    z->first_reply_us = -1;
    z->next_query_us = 0;
    note("connected to %s\n", z->endpoint);
    return 0;
}

/* Declare the publisher of a segment (once per session). */
static int zp_declare_publisher(zp_link *z, size_t segment, const char *key)
{
    if (!z->has_pub[segment]) {
        z_view_keyexpr_t ke;
        z_publisher_options_t opts;
        z_publisher_options_default(&opts);
        /* block, never drop: zenoh-pico's default drops a message when its transmit path is busy */
        opts.congestion_control = Z_CONGESTION_CONTROL_BLOCK;
        if (z_view_keyexpr_from_str(&ke, key) < 0 ||
            z_declare_publisher(z_loan(z->session), &z->pub[segment], z_loan(ke), &opts) < 0) {
            return -1;
        }
        z->has_pub[segment] = 1;
    }
    return 0;
}

static int zp_publish(void *ctx, size_t segment, const char *key, const uint8_t *payload, size_t len)
{
    zp_link *z = (zp_link *)ctx;
    z_owned_bytes_t bytes;
    if (!z->open) {
        return -1;
    }
    if (mono_us(NULL) - z->connected_at_us < HOLD_MAX_US &&
        (!zp_answered(z) || mono_us(NULL) - z->first_reply_us < SETTLE_US)) {
        return 1; /* (re)connected, the peer not answering yet (or its subscriptions not yet
                   * known to this session's publishers): hold the batches in the ring — the
                   * first ones of a session were lost otherwise */
    }
    if (zp_declare_publisher(z, segment, key) < 0) {
        return -1;
    }
    if (z_bytes_copy_from_buf(&bytes, payload, len) < 0) {
        return -1;
    }
    if (z_publisher_put(z_loan(z->pub[segment]), z_move(bytes), NULL) < 0) {
        return -1;
    }
    if (z->trace != NULL && len >= 20u) {
        uint64_t seq = 0;
        int b;
        for (b = 7; b >= 0; --b) { /* wire format: uint64 little-endian seq at offset 12 */
            seq = (seq << 8) | payload[12 + b];
        }
        fprintf(z->trace, "%lu %llu %lld\n", (unsigned long)segment, (unsigned long long)seq,
                (long long)mono_us(NULL));
    }
    return 0;
}

static int zp_liveliness(void *ctx, size_t segment, const char *key, int alive)
{
    zp_link *z = (zp_link *)ctx;
    if (!alive) {
        if (z->has_token[segment]) {
            z_drop(z_move(z->token[segment]));
            z->has_token[segment] = 0;
        }
        return 0;
    }
    if (!z->open) {
        return -1;
    }
    if (!z->has_token[segment]) {
        z_view_keyexpr_t ke;
        if (z_view_keyexpr_from_str(&ke, key) < 0 ||
            z_liveliness_declare_token(z_loan(z->session), &z->token[segment], z_loan(ke), NULL) < 0) {
            return -1;
        }
        z->has_token[segment] = 1;
    }
    {   /* declare the segment's publisher now, so it learns the subscribers before the first put */
        char imu[BODYCAP_NODE_KEY_MAX];
        const char *at = strstr(key, "/node/");
        if (at != NULL && (size_t)snprintf(imu, sizeof imu, "%.*s/imu/%s", (int)(at - key), key, at + 6) < sizeof imu &&
            zp_declare_publisher(z, segment, imu) < 0) {
            return -1;
        }
    }
    return 0;
}

/* ---- record platform (tests): messages to a file ------------------------------------------ */

typedef struct {
    const char *path;
    FILE *f;
} rec_link;

static int rec_connect(void *ctx)
{
    rec_link *r = (rec_link *)ctx;
    if (r->f == NULL) {
        r->f = fopen(r->path, "wb");
    }
    return r->f == NULL ? -1 : 0;
}

static void rec_disconnect(void *ctx)
{
    rec_link *r = (rec_link *)ctx;
    if (r->f != NULL) {
        fclose(r->f);
        r->f = NULL;
    }
}

static int rec_publish(void *ctx, size_t segment, const char *key, const uint8_t *payload, size_t len)
{
    rec_link *r = (rec_link *)ctx;
    size_t klen = strlen(key);
    uint8_t head[6];
    (void)segment;
    head[0] = (uint8_t)(klen & 0xFFu);
    head[1] = (uint8_t)(klen >> 8);
    fwrite(head, 1, 2, r->f);
    fwrite(key, 1, klen, r->f);
    head[2] = (uint8_t)(len & 0xFFu);
    head[3] = (uint8_t)((len >> 8) & 0xFFu);
    head[4] = (uint8_t)((len >> 16) & 0xFFu);
    head[5] = (uint8_t)((len >> 24) & 0xFFu);
    fwrite(head + 2, 1, 4, r->f);
    return fwrite(payload, 1, len, r->f) == len ? 0 : -1;
}

static int rec_liveliness(void *ctx, size_t segment, const char *key, int alive)
{
    (void)ctx;
    (void)segment;
    (void)key;
    (void)alive;
    return 0;
}

/* ---- command line --------------------------------------------------------------------------- */

static void usage(void)
{
    fprintf(stderr,
            "usage: bodycap-c-node --suit S --segments a,b,... --connect ENDPOINT [--rate HZ] [--batch N]\n"
            "                      [--duration S] [--source sim|csv:FILE|serial:DEV] [--buffer-s S]\n"
            "                      [--clock-id N] [--first-seq N] [--samples N] [--seed N] [--fault nan|saturate]\n"
            "                      [--no-mag] [--baud B] [--trace FILE]\n");
}

static uint32_t random_clock_id(void)
{
    uint32_t v = 0;
    FILE *f = fopen("/dev/urandom", "rb");
    if (f != NULL) {
        if (fread(&v, sizeof v, 1, f) != 1) {
            v = 0;
        }
        fclose(f);
    }
    return v != 0 ? v : (uint32_t)time(NULL) ^ (uint32_t)getpid();
}

static size_t split_segments(char *list, const char **out, size_t max)
{
    size_t n = 0;
    char *p = list;
    while (p != NULL && n <= max) {
        char *comma = strchr(p, ',');
        if (comma != NULL) {
            *comma = '\0';
        }
        if (n == max) {
            return max + 1u; /* too many */
        }
        out[n++] = p;
        p = comma != NULL ? comma + 1 : NULL;
    }
    return n;
}

int main(int argc, char **argv)
{
    const char *suit = NULL, *connect = NULL, *source_arg = "sim", *fault = NULL, *trace = NULL;
    char *segments_arg = NULL;
    const char *names[BODYCAP_NODE_MAX_SEGMENTS + 1];
    double rate = 100.0, duration = -1.0, buffer_s = 10.0;
    unsigned batch = 10, baud = 115200;
    long long clock_id = -1, seed = 0, max_samples = -1;
    unsigned long long first_seq = 0;
    int has_mag = 1, i, rc;
    size_t n_segments, per;
    bodycap_node_config cfg;
    bodycap_platform platform;
    bodycap_source source;
    bodycap_sim sim;
    bodycap_line_source lines;
    zp_link zl;
    rec_link rl;
    bodycap_sample *storage;
    static bodycap_node node;
    int64_t t_end = 0;

    for (i = 1; i < argc; ++i) {
        const char *a = argv[i];
        const char *v = i + 1 < argc ? argv[i + 1] : NULL;
        if (strcmp(a, "--no-mag") == 0) {
            has_mag = 0;
            continue;
        }
        if (strcmp(a, "--help") == 0 || strcmp(a, "-h") == 0) {
            usage();
            return 0;
        }
        if (v == NULL) {
            fprintf(stderr, "bodycap-c-node: %s needs a value\n", a);
            usage();
            return 2;
        }
        ++i;
        if (strcmp(a, "--suit") == 0) {
            suit = v;
        } else if (strcmp(a, "--segments") == 0) {
            segments_arg = argv[i];
        } else if (strcmp(a, "--connect") == 0) {
            connect = v;
        } else if (strcmp(a, "--rate") == 0) {
            rate = atof(v);
        } else if (strcmp(a, "--batch") == 0) {
            batch = (unsigned)atoi(v);
        } else if (strcmp(a, "--duration") == 0) {
            duration = atof(v);
        } else if (strcmp(a, "--source") == 0) {
            source_arg = v;
        } else if (strcmp(a, "--buffer-s") == 0) {
            buffer_s = atof(v);
        } else if (strcmp(a, "--clock-id") == 0) {
            clock_id = atoll(v);
        } else if (strcmp(a, "--seed") == 0) {
            seed = atoll(v);
        } else if (strcmp(a, "--first-seq") == 0) {
            first_seq = strtoull(v, NULL, 10);
        } else if (strcmp(a, "--samples") == 0) {
            max_samples = atoll(v);
        } else if (strcmp(a, "--fault") == 0) {
            fault = v;
        } else if (strcmp(a, "--baud") == 0) {
            baud = (unsigned)atoi(v);
        } else if (strcmp(a, "--trace") == 0) {
            trace = v;
        } else {
            fprintf(stderr, "bodycap-c-node: unknown option %s\n", a);
            usage();
            return 2;
        }
    }
    if (suit == NULL || segments_arg == NULL || connect == NULL) {
        fprintf(stderr, "bodycap-c-node: --suit, --segments and --connect are required\n");
        usage();
        return 2;
    }
    n_segments = split_segments(segments_arg, names, BODYCAP_NODE_MAX_SEGMENTS);

    memset(&cfg, 0, sizeof cfg);
    cfg.suit = suit;
    cfg.segments = names;
    cfg.n_segments = n_segments;
    cfg.rate_hz = rate;
    cfg.batch = batch;
    cfg.has_mag = has_mag;
    cfg.clock_id = clock_id >= 0 ? (uint32_t)clock_id : random_clock_id();
    cfg.first_seq = first_seq;
    /* what may have been lost in flight: the watchdog's silence plus a margin */
    cfg.resend_window_us = 4500000;

    if (strcmp(source_arg, "sim") == 0) {
        bodycap_sim_init(&sim, (uint32_t)seed);
        if (fault != NULL && strcmp(fault, "nan") == 0) {
            sim.nan_every = 10;
        } else if (fault != NULL && strcmp(fault, "saturate") == 0) {
            sim.saturate_every = 10;
        } else if (fault != NULL) {
            fprintf(stderr, "bodycap-c-node: unknown --fault %s (nan or saturate)\n", fault);
            return 2;
        }
        source.next = bodycap_sim_next;
        source.ctx = &sim;
    } else if (strncmp(source_arg, "csv:", 4) == 0 || strncmp(source_arg, "serial:", 7) == 0) {
        int serial = source_arg[0] == 's';
        const char *path = source_arg + (serial ? 7 : 4);
        if (bodycap_line_source_open(&lines, path, serial, baud, names, n_segments) != 0) {
            fprintf(stderr, "bodycap-c-node: cannot open %s: %s\n", path, strerror(errno));
            return 2;
        }
        source.next = bodycap_line_source_next;
        source.ctx = &lines;
    } else {
        fprintf(stderr, "bodycap-c-node: unknown --source %s (sim, csv:FILE or serial:DEV)\n", source_arg);
        return 2;
    }

    memset(&platform, 0, sizeof platform);
    platform.now_us = mono_us;
    if (strncmp(connect, "record:", 7) == 0) {
        memset(&rl, 0, sizeof rl);
        rl.path = connect + 7;
        platform.connect = rec_connect;
        platform.disconnect = rec_disconnect;
        platform.publish = rec_publish;
        platform.liveliness = rec_liveliness;
        platform.ctx = &rl;
    } else {
        memset(&zl, 0, sizeof zl);
        zl.endpoint = connect;
        zl.last_reply_us = -1;
        if (trace != NULL && (zl.trace = fopen(trace, "w")) == NULL) {
            fprintf(stderr, "bodycap-c-node: cannot open --trace %s: %s\n", trace, strerror(errno));
            return 2;
        }
        snprintf(zl.status_key, sizeof zl.status_key, "bodycap/%s/node/%s", suit, n_segments ? names[0] : "");
        platform.link_up = zp_link_up;
        platform.connect = zp_connect;
        platform.disconnect = zp_disconnect;
        platform.publish = zp_publish;
        platform.liveliness = zp_liveliness;
        platform.ctx = &zl;
    }

    per = (size_t)(rate * (buffer_s > 0.0 ? buffer_s : 0.0) + 0.5);
    if (per < 2u * BODYCAP_NODE_MAX_BATCH) {
        per = 2u * BODYCAP_NODE_MAX_BATCH;
    }
    storage = (bodycap_sample *)calloc(per * (n_segments ? n_segments : 1u), sizeof *storage);
    if (storage == NULL) {
        fprintf(stderr, "bodycap-c-node: out of memory for the %zu-sample buffer\n", per);
        return 2;
    }
    rc = bodycap_node_init(&node, &cfg, &source, &platform, storage, per * n_segments);
    if (rc != BODYCAP_NODE_OK) {
        fprintf(stderr, "bodycap-c-node: refused: %s\n", bodycap_node_strerror(rc));
        for (i = 0; (size_t)i < n_segments && (size_t)i < BODYCAP_NODE_MAX_SEGMENTS; ++i) {
            int j, dup = 0;
            for (j = 0; j < i; ++j) {
                dup |= strcmp(names[i], names[j]) == 0;
            }
            if (bodycap_node_check_name(names[i]) != 0) {
                fprintf(stderr, "bodycap-c-node: invalid segment name '%s'\n", names[i]);
            } else if (dup) {
                fprintf(stderr, "bodycap-c-node: duplicate segment '%s'\n", names[i]);
            }
        }
        free(storage);
        return 2;
    }
    signal(SIGINT, on_signal);
    signal(SIGTERM, on_signal);
    signal(SIGPIPE, SIG_IGN);
    printf("bodycap-c-node: suit %s, %zu segments, %.1f Hz, batch %u, clock id %lu, buffer %u samples per segment "
           "(%.1f s), endpoint %s\n",
           suit, n_segments, rate, batch, (unsigned long)cfg.clock_id, bodycap_node_capacity(&node),
           bodycap_node_capacity(&node) / rate, connect);
    fflush(stdout);
    if (duration >= 0.0) {
        t_end = mono_us(NULL) + (int64_t)(duration * 1.0e6);
    }
    while (!stop_requested) {
        int64_t now, due;
        if (bodycap_node_poll(&node) == BODYCAP_NODE_END) {
            break;
        }
        if (max_samples >= 0 && node.rings[0].head >= (uint64_t)max_samples) {
            node.ended = 1; /* --samples reached: publish the rest, then stop */
        }
        now = mono_us(NULL);
        if (duration >= 0.0 && now >= t_end) {
            break;
        }
        due = bodycap_node_next_due(&node);
        if (!node.connected && node.next_connect_us < due) {
            due = node.next_connect_us;
        }
        if (due > now) {
            struct timespec ts;
            int64_t wait = due - now > 20000 ? 20000 : due - now;
            ts.tv_sec = 0;
            ts.tv_nsec = (long)(wait * 1000);
            nanosleep(&ts, NULL);
        }
    }
    bodycap_node_stop(&node);
    printf("counters samples=%llu batches=%llu resent_samples=%llu overflow_dropped=%llu link_losses=%llu "
           "connects=%llu connect_failures=%llu\n",
           (unsigned long long)node.counters.samples, (unsigned long long)node.counters.batches,
           (unsigned long long)node.counters.resent_samples, (unsigned long long)node.counters.overflow_dropped,
           (unsigned long long)node.counters.link_losses, (unsigned long long)node.counters.connects,
           (unsigned long long)node.counters.connect_failures);
    fflush(stdout);
    if (strcmp(source_arg, "sim") != 0) {
        bodycap_line_source_close(&lines);
    }
    if (strncmp(connect, "record:", 7) != 0 && zl.trace != NULL) {
        fclose(zl.trace);
    }
    free(storage);
    return 0;
}
