/*
 * line_source.c - CSV file / serial device source of bodycap-c-node (line_source.h).
 */
#define _POSIX_C_SOURCE 200809L
#define _DEFAULT_SOURCE

#include "line_source.h"

#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <unistd.h>

static speed_t baud_of(unsigned baud)
{
    switch (baud) {
    case 9600: return B9600;
    case 19200: return B19200;
    case 38400: return B38400;
    case 57600: return B57600;
    case 230400: return B230400;
    case 460800: return B460800;
    case 921600: return B921600;
    default: return B115200;
    }
}

int bodycap_line_source_open(bodycap_line_source *src, const char *path, int serial, unsigned baud,
                             const char *const *names, size_t n_names)
{
    memset(src, 0, sizeof *src);
    src->names = names;
    src->n_names = n_names;
    src->serial = serial;
    src->fd = open(path, serial ? (O_RDONLY | O_NOCTTY | O_NONBLOCK) : O_RDONLY);
    if (src->fd < 0) {
        return -1;
    }
    if (serial) {
        struct termios tio;
        if (tcgetattr(src->fd, &tio) == 0) {
            cfmakeraw(&tio);
            cfsetispeed(&tio, baud_of(baud));
            cfsetospeed(&tio, baud_of(baud));
            tio.c_cflag |= CLOCAL | CREAD;
            (void)tcsetattr(src->fd, TCSANOW, &tio);
        }
    }
    return 0;
}

void bodycap_line_source_close(bodycap_line_source *src)
{
    if (src->fd >= 0) {
        close(src->fd);
        src->fd = -1;
    }
}

/* Next complete line into src->line; 1 = got one, 0 = none yet, -1 = end of input. */
static int read_line(bodycap_line_source *src)
{
    for (;;) {
        char *nl = memchr(src->buf, '\n', src->len);
        ssize_t got;
        if (nl != NULL) {
            size_t n = (size_t)(nl - src->buf);
            size_t keep = n < sizeof src->line - 1 ? n : sizeof src->line - 1;
            memcpy(src->line, src->buf, keep);
            src->line[keep] = '\0';
            if (keep > 0 && src->line[keep - 1] == '\r') {
                src->line[keep - 1] = '\0';
            }
            memmove(src->buf, nl + 1, src->len - n - 1);
            src->len -= n + 1;
            return 1;
        }
        if (src->len == sizeof src->buf) {
            src->len = 0; /* a line longer than the buffer: drop it */
            src->skipped++;
        }
        if (src->eof) {
            return -1;
        }
        got = read(src->fd, src->buf + src->len, sizeof src->buf - src->len);
        if (got > 0) {
            src->len += (size_t)got;
        } else if (got == 0 && !src->serial) {
            src->eof = 1;
        } else if (got < 0 && errno != EAGAIN && errno != EWOULDBLOCK && errno != EINTR) {
            src->eof = 1;
        } else {
            return 0;
        }
    }
}

/* Parse src->line; returns the segment index and fills *s, or -1 to skip the line. */
static int parse(bodycap_line_source *src, bodycap_sample *s)
{
    char *fields[12], *p = src->line, *end;
    size_t n = 0, i, k;
    if (p[0] == '\0' || p[0] == '#' || strncmp(p, "segment,", 8) == 0) {
        return -1;
    }
    while (p != NULL && n < 12) {
        char *c = strchr(p, ',');
        if (c != NULL) {
            *c = '\0';
        }
        fields[n++] = p;
        p = c != NULL ? c + 1 : NULL;
    }
    if (p != NULL || (n != 8 && n != 11)) {
        return -1;
    }
    for (i = 0; i < src->n_names; ++i) {
        if (strcmp(fields[0], src->names[i]) == 0) {
            break;
        }
    }
    if (i == src->n_names) {
        return -1;
    }
    s->t_us = strtoll(fields[1], &end, 10);
    if (end == fields[1] || *end != '\0') {
        return -1;
    }
    for (k = 0; k < 3; ++k) {
        s->mag[k] = NAN; /* no reading unless the line has one */
    }
    for (k = 2; k < n; ++k) {
        float v;
        if (k >= 8 && fields[k][0] == '\0') {
            continue; /* empty mag field: no reading */
        }
        v = strtof(fields[k], &end);
        if (end == fields[k] || *end != '\0') {
            return -1;
        }
        if (k < 5) {
            s->gyr[k - 2] = v;
        } else if (k < 8) {
            s->acc[k - 5] = v;
        } else {
            s->mag[k - 8] = v;
        }
    }
    return (int)i;
}

int bodycap_line_source_next(void *ctx, int64_t t_us, size_t n_segments, bodycap_sample *out, uint8_t *fresh)
{
    bodycap_line_source *src = (bodycap_line_source *)ctx;
    int got = 0;
    (void)t_us;
    for (;;) {
        bodycap_sample s;
        int idx, r;
        if (!src->has_line) {
            r = read_line(src);
            if (r == 0) {
                return got;
            }
            if (r < 0) {
                return got > 0 ? got : -1;
            }
            src->has_line = 1;
        }
        {
            char copy[sizeof src->line];
            memcpy(copy, src->line, sizeof copy);
            idx = parse(src, &s);
            memcpy(src->line, copy, sizeof copy); /* parse splits the line in place */
        }
        if (idx < 0 || (size_t)idx >= n_segments) {
            src->has_line = 0;
            src->skipped++;
            continue;
        }
        if (fresh[idx]) {
            return got; /* this segment already has its sample this call: keep the line */
        }
        out[idx] = s;
        fresh[idx] = 1;
        src->has_line = 0;
        got++;
    }
}
