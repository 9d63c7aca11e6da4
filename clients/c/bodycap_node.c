/*
 * bodycap_node.c - the portable node core (bodycap_node.h): sampling schedule, rings,
 * batching, sequence numbers, link-loss buffering and reconnection.  No OS calls, no heap.
 */
#include "bodycap_node.h"

#include <string.h>

#define MAX_BATCHES_PER_POLL 16u /* per segment: a backlog drains without starving sampling */
#define MAX_CATCHUP 64           /* sampling instants taken in one poll before skipping ahead */

int bodycap_node_check_name(const char *name)
{
    size_t n = 0;
    if (name == NULL) {
        return -1;
    }
    for (; name[n] != '\0'; ++n) {
        char c = name[n];
        int ok = (c >= 'a' && c <= 'z') || (c >= '0' && c <= '9') || c == '_' || c == '-';
        if (!ok || n >= BODYCAP_NODE_NAME_MAX) {
            return -1;
        }
    }
    return n == 0 ? -1 : 0;
}

const char *bodycap_node_strerror(int status)
{
    switch (status) {
    case BODYCAP_NODE_OK:
        return "ok";
    case BODYCAP_NODE_E_ARG:
        return "missing argument or callback";
    case BODYCAP_NODE_E_SUIT:
        return "invalid suit name: use 1-64 of a-z 0-9 _ -";
    case BODYCAP_NODE_E_SEGMENT:
        return "invalid segment name: use 1-64 of a-z 0-9 _ -";
    case BODYCAP_NODE_E_DUPLICATE:
        return "a segment is listed more than once";
    case BODYCAP_NODE_E_SEGMENTS:
        return "segment count outside 1..BODYCAP_NODE_MAX_SEGMENTS";
    case BODYCAP_NODE_E_RATE:
        return "rate must be > 0 Hz";
    case BODYCAP_NODE_E_BATCH:
        return "batch outside 1..BODYCAP_NODE_MAX_BATCH";
    case BODYCAP_NODE_E_STORAGE:
        return "sample storage smaller than two batches per segment";
    case BODYCAP_NODE_END:
        return "source ended";
    default:
        return "unknown status";
    }
}

static size_t append(char *dst, size_t at, const char *s)
{
    while (*s != '\0' && at + 1 < BODYCAP_NODE_KEY_MAX) {
        dst[at++] = *s++;
    }
    dst[at] = '\0';
    return at;
}

static const char *make_key(bodycap_node *node, const char *kind, size_t segment)
{
    size_t at = append(node->key, 0, "bodycap/");
    at = append(node->key, at, node->cfg.suit);
    at = append(node->key, at, kind);
    (void)append(node->key, at, node->cfg.segments[segment]);
    return node->key;
}

int bodycap_node_init(bodycap_node *node, const bodycap_node_config *cfg, const bodycap_source *source,
                      const bodycap_platform *platform, bodycap_sample *storage, size_t storage_len)
{
    size_t i, j, per;
    if (node == NULL || cfg == NULL || source == NULL || platform == NULL || storage == NULL ||
        source->next == NULL || platform->now_us == NULL || platform->connect == NULL ||
        platform->publish == NULL || platform->liveliness == NULL || cfg->segments == NULL) {
        return BODYCAP_NODE_E_ARG;
    }
    if (bodycap_node_check_name(cfg->suit) != 0) {
        return BODYCAP_NODE_E_SUIT;
    }
    if (cfg->n_segments == 0 || cfg->n_segments > BODYCAP_NODE_MAX_SEGMENTS) {
        return BODYCAP_NODE_E_SEGMENTS;
    }
    for (i = 0; i < cfg->n_segments; ++i) {
        if (bodycap_node_check_name(cfg->segments[i]) != 0) {
            return BODYCAP_NODE_E_SEGMENT;
        }
        for (j = 0; j < i; ++j) {
            if (strcmp(cfg->segments[i], cfg->segments[j]) == 0) {
                return BODYCAP_NODE_E_DUPLICATE;
            }
        }
    }
    if (!(cfg->rate_hz > 0.0) || cfg->rate_hz > 1.0e6) {
        return BODYCAP_NODE_E_RATE;
    }
    if (cfg->batch < 1u || cfg->batch > BODYCAP_NODE_MAX_BATCH) {
        return BODYCAP_NODE_E_BATCH;
    }
    per = storage_len / cfg->n_segments;
    if (per < 2u * cfg->batch) {
        return BODYCAP_NODE_E_STORAGE;
    }
    if (per > 0xFFFFFFFFu) {
        per = 0xFFFFFFFFu;
    }
    memset(node, 0, sizeof *node);
    node->cfg = *cfg;
    node->cfg.has_mag = cfg->has_mag != 0;
    if (node->cfg.resend_window_us <= 0) {
        node->cfg.resend_window_us = 1000000;
    }
    if (node->cfg.backoff_min_us <= 0) {
        node->cfg.backoff_min_us = 100000;
    }
    if (node->cfg.backoff_max_us < node->cfg.backoff_min_us) {
        node->cfg.backoff_max_us = node->cfg.backoff_min_us > 2000000 ? node->cfg.backoff_min_us : 2000000;
    }
    node->source = *source;
    node->platform = *platform;
    for (i = 0; i < cfg->n_segments; ++i) {
        node->rings[i].ring = storage + i * per;
        node->rings[i].capacity = (uint32_t)per;
    }
    node->period_us = (int64_t)(1.0e6 / cfg->rate_hz + 0.5);
    if (node->period_us < 1) {
        node->period_us = 1;
    }
    node->next_sample_us = platform->now_us(platform->ctx);
    node->next_connect_us = node->next_sample_us;
    node->backoff_us = node->cfg.backoff_min_us;
    return BODYCAP_NODE_OK;
}

uint32_t bodycap_node_capacity(const bodycap_node *node)
{
    return node->rings[0].capacity;
}

int64_t bodycap_node_next_due(const bodycap_node *node)
{
    return node->next_sample_us;
}

static void store(bodycap_node *node, bodycap_node_ring *r, const bodycap_sample *s)
{
    if (r->head - r->sent >= r->capacity) { /* the slot to overwrite holds an unsent sample */
        if (r->sent >= r->max_sent) {
            node->counters.overflow_dropped++; /* never sent: lost */
        }                                      /* else only its resend is given up */
        r->sent++;
        if (r->max_sent < r->sent) {
            r->max_sent = r->sent;
        }
    }
    r->ring[r->head % r->capacity] = *s;
    r->head++;
}

static void sample_once(bodycap_node *node, int64_t t_us)
{
    size_t i, n = node->cfg.n_segments;
    int got;
    memset(node->fresh, 0, n);
    for (i = 0; i < n; ++i) {
        node->scratch[i].t_us = t_us;
    }
    got = node->source.next(node->source.ctx, t_us, n, node->scratch, node->fresh);
    if (got < 0) {
        node->ended = 1;
        return;
    }
    for (i = 0; i < n; ++i) {
        if (node->fresh[i]) {
            store(node, &node->rings[i], &node->scratch[i]);
            node->counters.samples++;
        }
    }
}

static void link_lost(bodycap_node *node, int64_t now)
{
    size_t i;
    /* samples the window covers may still have been in flight: send them again (the server's
     * sequence checker drops what it already has as seq_repeat) */
    uint64_t window = (uint64_t)((double)node->cfg.resend_window_us * node->cfg.rate_hz / 1.0e6) + 1u;
    node->connected = 0;
    node->counters.link_losses++;
    node->lost_at_us = now;
    if (node->platform.disconnect != NULL) {
        node->platform.disconnect(node->platform.ctx);
    }
    for (i = 0; i < node->cfg.n_segments; ++i) {
        bodycap_node_ring *r = &node->rings[i];
        uint64_t oldest = r->head > r->capacity ? r->head - r->capacity : 0u;
        uint64_t back = r->sent > window ? r->sent - window : 0u;
        r->sent = back > oldest ? back : oldest; /* counts, not sequence numbers: no wrap */
    }
    node->backoff_us = node->cfg.backoff_min_us;
    node->next_connect_us = now + node->backoff_us;
}

static void try_connect(bodycap_node *node, int64_t now)
{
    size_t i;
    if (node->platform.connect(node->platform.ctx) != 0) {
        node->counters.connect_failures++;
        node->next_connect_us = now + node->backoff_us;
        node->backoff_us = node->backoff_us * 2 > node->cfg.backoff_max_us ? node->cfg.backoff_max_us
                                                                            : node->backoff_us * 2;
        return;
    }
    node->connected = 1;
    node->counters.connects++;
    node->backoff_us = node->cfg.backoff_min_us;
    for (i = 0; i < node->cfg.n_segments; ++i) {
        if (node->platform.liveliness(node->platform.ctx, i, make_key(node, "/node/", i), 1) != 0) {
            link_lost(node, now);
            return;
        }
    }
}

/* Publish the batches that are due; with flush, partial ones too.  Returns 0, or -1 on link loss. */
static int publish_due(bodycap_node *node, int flush, int64_t now)
{
    size_t i;
    for (i = 0; i < node->cfg.n_segments; ++i) {
        bodycap_node_ring *r = &node->rings[i];
        unsigned k;
        for (k = 0; k < MAX_BATCHES_PER_POLL; ++k) {
            uint64_t pending = r->head - r->sent, s;
            uint16_t n;
            int rc;
            bodycap_writer w;
            size_t len = 0;
            if (pending == 0 || (pending < node->cfg.batch && !flush)) {
                break;
            }
            n = (uint16_t)(pending < node->cfg.batch ? pending : node->cfg.batch);
            if (bodycap_writer_begin(&w, node->payload, sizeof node->payload, node->cfg.clock_id,
                                     node->cfg.first_seq + r->sent,
                                     node->cfg.has_mag) != BODYCAP_WIRE_OK) {
                return -1;
            }
            for (s = r->sent; s < r->sent + n; ++s) {
                const bodycap_sample *x = &r->ring[s % r->capacity];
                (void)bodycap_writer_add(&w, x->t_us, x->gyr, x->acc, x->mag);
            }
            (void)bodycap_writer_finish(&w, &len);
            rc = node->platform.publish(node->platform.ctx, i, make_key(node, "/imu/", i), node->payload, len);
            if (rc > 0) {
                return 0; /* the platform holds publishing (no receiver yet): keep buffering */
            }
            if (rc < 0) {
                link_lost(node, now);
                return -1;
            }
            node->counters.batches++;
            if (r->sent < r->max_sent) {
                uint64_t again = r->max_sent - r->sent;
                node->counters.resent_samples += again < n ? again : n;
            }
            r->sent += n;
            if (r->max_sent < r->sent) {
                r->max_sent = r->sent;
            }
        }
    }
    return 0;
}

static int all_sent(const bodycap_node *node)
{
    size_t i;
    for (i = 0; i < node->cfg.n_segments; ++i) {
        if (node->rings[i].head != node->rings[i].sent) {
            return 0;
        }
    }
    return 1;
}

int bodycap_node_poll(bodycap_node *node)
{
    int64_t now = node->platform.now_us(node->platform.ctx);
    int taken = 0;
    while (!node->ended && now >= node->next_sample_us) {
        if (taken++ >= MAX_CATCHUP) { /* far behind (a blocked platform call): skip ahead */
            node->next_sample_us = now + node->period_us;
            break;
        }
        sample_once(node, node->next_sample_us);
        node->next_sample_us += node->period_us;
    }
    if (node->connected && node->platform.link_up != NULL && !node->platform.link_up(node->platform.ctx)) {
        link_lost(node, now);
    }
    if (!node->connected && now >= node->next_connect_us) {
        try_connect(node, now);
    }
    if (node->connected) {
        (void)publish_due(node, node->ended, now);
    }
    return node->ended && node->connected && all_sent(node) ? BODYCAP_NODE_END : BODYCAP_NODE_OK;
}

void bodycap_node_stop(bodycap_node *node)
{
    size_t i;
    int64_t now = node->platform.now_us(node->platform.ctx);
    if (!node->connected) {
        return;
    }
    for (i = 0; i < 64u && !all_sent(node) && node->connected; ++i) {
        (void)publish_due(node, 1, now);
    }
    if (node->connected) {
        for (i = 0; i < node->cfg.n_segments; ++i) {
            (void)node->platform.liveliness(node->platform.ctx, i, make_key(node, "/node/", i), 0);
        }
        if (node->platform.disconnect != NULL) {
            node->platform.disconnect(node->platform.ctx);
        }
        node->connected = 0;
    }
}
