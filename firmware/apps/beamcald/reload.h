/* Table loading and hot reload: validate into the spare kernel, then swap. */
#ifndef BCD_RELOAD_H
#define BCD_RELOAD_H

#include <stdint.h>
#include <sys/types.h>
#include <time.h>

#include "beamcal/bc_correct.h"

typedef struct bcd_tables {
    void *memory[2];            /* two bc_kernel_size() areas, allocated once at start */
    bc_kernel *kernel[2];
    int active;                 /* index of the kernel in use */
    const char *path;
    const char *origin;         /* "FILE:LINE: key 'table'" if the path came from --config, else NULL */
    bc_kernel_path_id kernel_path; /* resolved at start (never AUTO) */
    /* identity of the file last loaded, for --watch-table */
    dev_t dev;
    ino_t ino;
    off_t size;
    struct timespec mtime;
} bcd_tables;

/* Allocate both areas; resolve the kernel path (AUTO: BEAMCAL_KERNEL_PATH or the best). 0 on
 * success, -1 out of memory, -2 a kernel path this binary or CPU cannot run (reason printed). */
int bcd_tables_init(bcd_tables *t, const char *path, bc_kernel_path_id kernel_path);
void bcd_tables_free(bcd_tables *t);

/* Read, validate and build into the spare slot; on success make it active. On failure write one
 * log line (why: bc_strerror, field, laser) to stderr and keep the old table. 0 on success. */
int bcd_tables_load(bcd_tables *t, const char *why);

/* 1 if the file's identity (inode, size, mtime) differs from the last load attempt. */
int bcd_tables_changed(bcd_tables *t);

static inline const bc_kernel *bcd_tables_active(const bcd_tables *t)
{
    return t->kernel[t->active];
}

#endif
