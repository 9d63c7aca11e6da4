/*
 * line_source.h - a bodycap_source reading the multi-segment line protocol (version 2,
 * docs/nodes.md) from a CSV file or a serial device, for bodycap-c-node on Linux:
 *     segment,t_us,gx,gy,gz,ax,ay,az[,mx,my,mz]
 * Each call returns at most one sample per segment: the rest waits for the next call.
 */
#ifndef BODYCAP_LINE_SOURCE_H
#define BODYCAP_LINE_SOURCE_H

#include <stddef.h>
#include <stdint.h>

#include "../bodycap_wire.h"

typedef struct {
    int fd;
    int serial;
    int eof;
    const char *const *names;
    size_t n_names;
    char buf[4096];
    size_t len;          /* bytes in buf */
    char line[600];
    int has_line;        /* line holds a parsed-later line kept for the next call */
    unsigned long skipped;
} bodycap_line_source;

int bodycap_line_source_open(bodycap_line_source *src, const char *path, int serial, unsigned baud,
                             const char *const *names, size_t n_names);
int bodycap_line_source_next(void *ctx, int64_t t_us, size_t n_segments, bodycap_sample *out, uint8_t *fresh);
void bodycap_line_source_close(bodycap_line_source *src);

#endif
