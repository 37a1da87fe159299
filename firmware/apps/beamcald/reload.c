/* Table loading and hot reload. */
#define _GNU_SOURCE
#include "reload.h"
#include "notify.h"

#include <errno.h>
#include <fcntl.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <unistd.h>

#include "beamcal/bc_table.h"

#define BCD_TABLE_FILE_MAX (1u << 20)

static uint8_t file_buffer[BCD_TABLE_FILE_MAX];
static bc_table parsed;

/* "FILE:LINE: key 'table': " in front of a message when the path came from --config */
#define ORIGIN(t) ((t)->origin ? (t)->origin : ""), ((t)->origin ? ": " : "")

int bcd_tables_init(bcd_tables *t, const char *path, bc_kernel_path_id kernel_path)
{
    memset(t, 0, sizeof *t);
    t->path = path;
    bc_status st = BC_OK;
    if (kernel_path == BC_KERNEL_PATH_AUTO)
        st = bc_kernel_path_default(&kernel_path);
    else if (!bc_kernel_path_supported(kernel_path))
        st = BC_ERR_KERNEL_PATH_UNSUPPORTED;
    if (st != BC_OK) {
        const char *env = getenv("BEAMCAL_KERNEL_PATH");
        bcd_log(LOG_ERR, "beamcald: kernel path %s: %s (this CPU runs up to %s)\n",
                kernel_path == BC_KERNEL_PATH_COUNT && env ? env : bc_kernel_path_name(kernel_path),
                bc_strerror(st), bc_kernel_path_name(bc_kernel_path_best()));
        return -2;
    }
    t->kernel_path = kernel_path;
    size_t size = (bc_kernel_size() + 63u) & ~(size_t)63u;
    for (int i = 0; i < 2; i++) {
        t->memory[i] = aligned_alloc(64, size);
        if (!t->memory[i])
            return -1;
        memset(t->memory[i], 0, size);
    }
    t->active = -1;
    return 0;
}

void bcd_tables_free(bcd_tables *t)
{
    for (int i = 0; i < 2; i++)
        free(t->memory[i]);
    memset(t, 0, sizeof *t);
}

static void remember_identity(bcd_tables *t, const struct stat *st)
{
    t->dev = st->st_dev;
    t->ino = st->st_ino;
    t->size = st->st_size;
    t->mtime = st->st_mtim;
}

int bcd_tables_changed(bcd_tables *t)
{
    struct stat st;
    if (stat(t->path, &st) != 0)
        return 0;  /* a missing file is not a new table; the next successful stat decides */
    return st.st_dev != t->dev || st.st_ino != t->ino || st.st_size != t->size ||
           st.st_mtim.tv_sec != t->mtime.tv_sec || st.st_mtim.tv_nsec != t->mtime.tv_nsec;
}

int bcd_tables_load(bcd_tables *t, const char *why)
{
    int fd = open(t->path, O_RDONLY | O_CLOEXEC);
    if (fd < 0) {
        bcd_log(LOG_ERR, "beamcald: %s%stable %s (%s): cannot open: %s%s\n", ORIGIN(t), t->path, why, strerror(errno),
                t->active >= 0 ? "; keeping the current table" : "");
        return -1;
    }
    struct stat st;
    if (fstat(fd, &st) == 0)
        remember_identity(t, &st);
    size_t length = 0;
    int err = 0;
    for (int guard = 0; guard < 4096; guard++) {
        ssize_t n = read(fd, file_buffer + length, sizeof file_buffer - length);
        if (n < 0 && errno == EINTR)
            continue;
        if (n < 0) {
            err = errno;
            break;
        }
        if (n == 0)
            break;
        length += (size_t)n;
        if (length == sizeof file_buffer) {
            err = EFBIG;
            break;
        }
    }
    close(fd);
    if (err) {
        bcd_log(LOG_ERR, "beamcald: %s%stable %s (%s): cannot read: %s%s\n", ORIGIN(t), t->path, why, strerror(err),
                t->active >= 0 ? "; keeping the current table" : "");
        return -1;
    }
    bc_table_diagnostic diag = {-1, NULL};
    bc_status st_parse = bc_table_parse(file_buffer, length, &parsed, &diag);
    int spare = t->active == 0 ? 1 : 0;
    bc_kernel *k = NULL;
    bc_status st_init = st_parse == BC_OK ? bc_kernel_init_path(t->memory[spare], bc_kernel_size(), &parsed, t->kernel_path, &k) : st_parse;
    if (st_init != BC_OK) {
        char where[96];
        bcd_log(LOG_ERR, "beamcald: %s%stable %s (%s) refused: %s%s%s\n", ORIGIN(t), t->path, why, bc_strerror(st_init),
                bc_table_diagnostic_text(st_parse != BC_OK ? &diag : NULL, where, sizeof where),
                t->active >= 0 ? "; keeping the current table" : "");
        return -1;
    }
    t->kernel[spare] = k;
    t->active = spare;
    bcd_log(LOG_INFO, "beamcald: table %s (%s) loaded: id %08x, %u lasers, model %s, kernel path %s\n",
            t->path, why, bc_kernel_table_id(k), parsed.laser_count, bc_model_name(parsed.model_id),
            bc_kernel_path(k));
    return 0;
}
