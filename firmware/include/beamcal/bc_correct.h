/* The correction kernel: Eq. (1) (or the factory model) applied with precomputed tables. */
#ifndef BC_CORRECT_H
#define BC_CORRECT_H

#include <stddef.h>
#include <stdint.h>

#include "beamcal/bc_error.h"
#include "beamcal/bc_packet.h"
#include "beamcal/bc_table.h"

#ifdef __cplusplus
extern "C" {
#endif

/* Everything precomputed at table load. Large (~600 KB): allocate once, never in the hot path. */
typedef struct bc_kernel bc_kernel;
size_t bc_kernel_size(void);

/* Implementations of the kernel, all in one library, chosen at bc_kernel_init by CPU feature
 * detection. Every path gives bit-identical output (same float32 operations, no contraction). */
typedef enum bc_kernel_path_id {
    BC_KERNEL_PATH_AUTO = 0,     /* BEAMCAL_KERNEL_PATH if set, else the best supported */
    BC_KERNEL_PATH_GENERIC,      /* portable C, the baseline target's vectorisation */
    BC_KERNEL_PATH_AVX2,         /* x86-64-v3: AVX2 + FMA + BMI2, permute window lookup */
    BC_KERNEL_PATH_AVX512,       /* AVX-512 F+BW+VL+DQ */
    BC_KERNEL_PATH_AVX512_VBMI2, /* the same with 8/16-bit compress (VBMI2) */
    BC_KERNEL_PATH_NEON,         /* aarch64 Advanced SIMD */
    BC_KERNEL_PATH_COUNT
} bc_kernel_path_id;

/* "auto", "generic", "avx2", "avx512", "avx512vbmi2", "neon"; "invalid" for other values. */
const char *bc_kernel_path_name(bc_kernel_path_id path);
/* The id of a name above; BC_KERNEL_PATH_COUNT if the name is unknown (or NULL). */
bc_kernel_path_id bc_kernel_path_from_name(const char *name);
/* 1 if the path is compiled into this library (for this architecture). */
int bc_kernel_path_built(bc_kernel_path_id path);
/* 1 if the path is built into this library and this CPU can execute it (AUTO: 1). */
int bc_kernel_path_supported(bc_kernel_path_id path);
/* The best path this library and CPU support (ignores BEAMCAL_KERNEL_PATH). */
bc_kernel_path_id bc_kernel_path_best(void);
/* The path bc_kernel_init will use: the environment variable BEAMCAL_KERNEL_PATH
 * (generic|avx2|avx512|avx512vbmi2|neon, or auto / empty / unset for the best). Returns
 * BC_ERR_KERNEL_PATH_UNKNOWN for another value, BC_ERR_KERNEL_PATH_UNSUPPORTED for a path
 * this library or CPU cannot run; *path is set in every case (the requested one, or COUNT). */
BC_MUST_USE bc_status bc_kernel_path_default(bc_kernel_path_id *path);

/* memory: caller-owned, bc_kernel_size() bytes, aligned to 64 (else BC_ERR_ALIGNMENT). Uses
 * bc_kernel_path_default. */
BC_MUST_USE bc_status bc_kernel_init(void *memory, const bc_table *table, bc_kernel **kernel);
/* The same with the size of memory (BC_ERR_BUFFER_TOO_SMALL below bc_kernel_size()) and an
 * explicit path (AUTO: as bc_kernel_init); BC_ERR_KERNEL_PATH_UNSUPPORTED if this library or CPU
 * cannot run it. */
BC_MUST_USE bc_status bc_kernel_init_path(void *memory, size_t size, const bc_table *table,
                                          bc_kernel_path_id path, bc_kernel **kernel);
uint32_t bc_kernel_table_id(const bc_kernel *kernel);

/* The firing angle used for the points (protocol/sensor-packet.md, "The encoder angle"):
 * INTERPOLATED (the default after init): epsilon + phi, the interpolated angle without rounding;
 * ROUNDED: epsilon, rounded to 0.01 deg as velodyne-decoder 3.1 does (for agreement with it).
 * The integer output azimuth_cdeg is epsilon in both modes. */
typedef enum bc_azimuth_mode {
    BC_AZIMUTH_INTERPOLATED = BC_PKT_AZIMUTH_MODE_INTERPOLATED,
    BC_AZIMUTH_ROUNDED = BC_PKT_AZIMUTH_MODE_ROUNDED
} bc_azimuth_mode;
/* Any mode other than ROUNDED selects INTERPOLATED; a NULL kernel is ignored. Not thread-safe
 * against a concurrent correction with the same kernel (set it before sharing the kernel). */
void bc_kernel_set_azimuth_mode(bc_kernel *kernel, bc_azimuth_mode mode);
bc_azimuth_mode bc_kernel_azimuth_mode(const bc_kernel *kernel);
/* Name of the path an initialised kernel runs ("generic", "avx2", ...); for NULL the name of
 * the path bc_kernel_init would choose now, or "unsupported" if that is an error. */
const char *bc_kernel_path(const bc_kernel *kernel);

/* Caller-owned structure-of-arrays output; every array has `capacity` elements. */
typedef struct bc_points {
    float *x_m, *y_m, *z_m;          /* sensor frame of Eq. (1) */
    uint8_t *intensity;
    uint8_t *laser_id;
    uint16_t *time_offset_100ns;     /* firing time after the packet's GPS timestamp */
    uint16_t *azimuth_cdeg;          /* optional (may be NULL): encoder angle epsilon */
    uint16_t *range_raw;             /* optional (may be NULL) */
    uint8_t *block;                  /* optional (may be NULL) */
    size_t capacity;
    size_t count;                    /* points written by the last call */
} bc_points;

typedef struct bc_correct_counters {
    uint64_t packets;
    uint64_t points;
    uint64_t no_return;         /* zero-range slots skipped */
    uint64_t disabled_laser;    /* returns of lasers flagged disabled (or beyond laser_count) */
    uint64_t dual_duplicate;    /* last returns equal to the strongest, emitted once */
    uint64_t malformed[BC_STATUS_COUNT]; /* rejected packets by reason */
} bc_correct_counters;

/* Accounting invariant: points + no_return + dual_duplicate + disabled_laser
 * == BC_PKT_POINTS_PER_PACKET * packets (packets counts accepted datagrams only).
 * counters may be NULL. Only x_m, y_m, z_m are required in bc_points; every other array may be
 * NULL. Points are written in wire (slot) order. */

/* Decode + correct one datagram; appends nothing on error (counted in counters->malformed).
 * out->capacity must be >= BC_PKT_POINTS_PER_PACKET; elements [count, 384) of the arrays may be
 * overwritten (branch-free compaction). Uses ~12 KB of stack, no heap, no system calls. */
BC_MUST_USE bc_status bc_correct_packet(const bc_kernel *kernel, const uint8_t *bytes, size_t length,
                            bc_points *out, bc_correct_counters *counters);

/* Correct an already decoded packet (the benchmark's inner loop). */
BC_MUST_USE bc_status bc_correct_decoded(const bc_kernel *kernel, const bc_decoded_packet *packet,
                             bc_points *out, bc_correct_counters *counters);

#ifdef __cplusplus
}
#endif

#endif
