/* Private: the correction kernel's precomputed state and its per-CPU implementations.
 *
 * The kernel source (kernel/bc_kernel_path.c) is compiled once per path with the target flags of
 * that path (firmware/CMakeLists.txt) into functions with a distinct suffix, bc_*_generic,
 * bc_*_avx2, ...; bc_kernel_init (bc_correct.c, compiled for the baseline target) picks one by
 * CPU feature detection and stores its table of functions in the kernel. Every path gives the
 * same points in the same order with bit-identical integer fields (epsilon, range, intensity,
 * laser, block, firing time); x, y, z are bit-identical between generic and neon (the same
 * float32 operations without contraction) and within a few float32 ulps on the paths that fuse
 * multiply-adds (avx2, avx512) (tests/c/test_kernel_paths.c). */
#ifndef BC_KERNEL_INTERNAL_H
#define BC_KERNEL_INTERNAL_H

#include <stdint.h>

#include "beamcal/bc_correct.h"

#define BC_NSLOT BC_PKT_POINTS_PER_PACKET
#define BC_NLASER BC_PKT_LASER_COUNT
#define BC_NCOLUMN (BC_NSLOT / BC_NLASER)
/* the split cos/sin grids repeat their first entries past 36000, so a window lookup starting
 * at any angle < 36000 reads in bounds (the window code still refuses a window that wraps) */
#define BC_EPS_PAD 64

typedef struct bc_kernel_ops {
    bc_kernel_path_id path;
    bc_status (*correct_packet)(const bc_kernel *kernel, const uint8_t *bytes, size_t length,
                                bc_points *out, bc_correct_counters *counters);
    /* packet already checked by bc_correct_decoded */
    void (*correct_decoded)(const bc_kernel *kernel, const bc_decoded_packet *packet,
                            bc_points *out, bc_correct_counters *counters);
} bc_kernel_ops;

struct bc_kernel {
    /* cos and sin of the encoder grid a * 0.01 deg, float32 (computed in double, rounded),
     * interleaved as the bits cos | sin << 32: one 64-bit gather fetches both, half the
     * gathered elements of two float tables (1.4-1.5 vs 0.9-1.0 Gpts/s for eq1 on Zen 4). */
    _Alignas(64) uint64_t cos_sin_eps[BC_PKT_ROTATION_UNITS_PER_REV];
    /* the same values as two float grids (the AVX2 and NEON window lookups read 8 or 16
     * consecutive cosines with one load) */
    _Alignas(64) float cos_eps[BC_PKT_ROTATION_UNITS_PER_REV + BC_EPS_PAD];
    _Alignas(64) float sin_eps[BC_PKT_ROTATION_UNITS_PER_REV + BC_EPS_PAD];
    _Alignas(64) float cos_d[BC_NLASER];
    _Alignas(64) float sin_d[BC_NLASER];
    _Alignas(64) float cos_b[BC_NLASER];
    _Alignas(64) float sin_b[BC_NLASER];
    _Alignas(64) float cd_cb[BC_NLASER];       /* cos(delta) cos(beta) */
    _Alignas(64) float cd_sb[BC_NLASER];       /* cos(delta) sin(beta) */
    _Alignas(64) float h_sb[BC_NLASER];        /* H sin(beta) */
    _Alignas(64) float h_cb[BC_NLASER];        /* H cos(beta) */
    _Alignas(64) float h_over_cd[BC_NLASER];   /* H / cos(delta) (|delta| <= 0.7 rad) */
    _Alignas(64) float range_scale[BC_NLASER]; /* s * 0.002 m */
    _Alignas(64) float dist_m[BC_NLASER];      /* D */
    _Alignas(64) float horiz_m[BC_NLASER];     /* H */
    _Alignas(64) float vert_m[BC_NLASER];      /* V */
    _Alignas(64) float dx_m[BC_NLASER];        /* Dx */
    _Alignas(64) float dy_m[BC_NLASER];        /* Dy */
    _Alignas(64) float tp_alpha_x[BC_NLASER];  /* Dx - D - 2.40 (D - Dx)/(25.04 - 2.40) */
    _Alignas(64) float tp_beta_x[BC_NLASER];   /* (D - Dx)/(25.04 - 2.40) */
    _Alignas(64) float tp_alpha_y[BC_NLASER];  /* Dy - D - 1.93 (D - Dy)/(25.04 - 1.93) */
    _Alignas(64) float tp_beta_y[BC_NLASER];   /* (D - Dy)/(25.04 - 1.93) */
    _Alignas(64) int32_t near_raw[BC_NLASER];  /* two-point region: range_raw < near_raw */
    /* the firing time t(b, j) [0.1 us] of every slot, single return [0] and dual return [1] */
    _Alignas(64) uint16_t toff_slot[2][BC_NSLOT];
    /* left-pack table: lpack8[m][k] = index of the k-th set bit of m (0 past popcount(m)) */
    _Alignas(64) uint8_t lpack8[256][8];
    _Alignas(64) uint8_t enabled[BC_NLASER];
    const bc_kernel_ops *ops;
    /* the scale of the angle fraction phi [0.01 deg] into radians: pi/18000 (interpolated,
     * the default) or 0 (rounded: the grid entries exactly, bc_angle_refine) */
    float frac_scale;
    int all_enabled;
    uint32_t table_id;
    uint8_t model_id;
    /* the left-pack table widened for the AVX2 compaction: lpack16[m][2k + b] = 2 lpack8[m][k] + b
     * (the byte shuffle of 8 uint16 lanes) */
    _Alignas(64) uint8_t lpack16[256][16];
    /* what the AVX2 point loop's compaction of a chunk with mask m loads, in one 64-byte entry
     * (one scaled index for all three): idx32[k] = lpack8[m][k] (the vpermps index), idx8 =
     * lpack8[m], time[k] = tpat[lpack8[m][k]]: the firing times of a packed chunk without a
     * shuffle. Chunk j's slot 8 j + k fires at toff_slot[d][8 j] + tpat[k] in both return modes
     * (protocol/sensor-packet.md: 6 us per group of 4 lasers, the 0/1.26/2.46/3.66 us pattern),
     * so its packed times are tchunk[d][8 j ..] + time; tchunk[d][i] = toff_slot[d][8 (i / 8)];
     * toff_pattern: the tables were checked to have that form (else the byte shuffle) */
    _Alignas(64) struct bc_lpack_entry {
        uint32_t idx32[8];
        uint16_t time[8];
        uint8_t idx8[8];
        uint8_t pad[8];
    } lpk[256];
    _Alignas(64) uint16_t tchunk[2][BC_NSLOT];
    /* the laser id of the first slot of chunk j in every byte, at byte 8 (j % 8): laser id l0
     * + lpack8[m] by a byte add, addressed from the kernel like every table of the loop */
    _Alignas(64) uint8_t chunk_laser[BC_NLASER];
    int toff_pattern;
};

/* The per-path entry points (kernel/bc_kernel_path.c with BC_PATH_SUFFIX). */
#define BC_DECLARE_KERNEL_PATH(suffix)                                                         \
    extern const bc_kernel_ops bc_kernel_ops_##suffix;
BC_DECLARE_KERNEL_PATH(generic)
BC_DECLARE_KERNEL_PATH(avx2)
BC_DECLARE_KERNEL_PATH(avx512)
BC_DECLARE_KERNEL_PATH(avx512vbmi2)
BC_DECLARE_KERNEL_PATH(neon)
#undef BC_DECLARE_KERNEL_PATH

#endif
