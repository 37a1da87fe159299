/* Private: HDL-64E S2 firing times (protocol/sensor-packet.md), as compile-time tables.
 * bc_firing_t_s[c][j] = f32((48.0*c + 6.0*floor(j/4) + pattern[j%4]) * 1e-6): float64 arithmetic
 * in velodyne-decoder's order, then rounded to binary32 (test_packet checks it at run time). */
#ifndef BC_FIRING_H
#define BC_FIRING_H

#include <stdint.h>

#define BC_PAT_US(k) ((k) == 0 ? 0.0 : (k) == 1 ? 1.26 : (k) == 2 ? 2.46 : 3.66)
#define BC_T_S(c, j) ((float)((48.0 * (c) + 6.0 * ((j) / 4) + BC_PAT_US((j) % 4)) * 1e-6))
#define BC_T_ROW4(c, j) BC_T_S(c, j), BC_T_S(c, (j) + 1), BC_T_S(c, (j) + 2), BC_T_S(c, (j) + 3)
#define BC_T_ROW(c) {BC_T_ROW4(c, 0), BC_T_ROW4(c, 4), BC_T_ROW4(c, 8), BC_T_ROW4(c, 12), \
                     BC_T_ROW4(c, 16), BC_T_ROW4(c, 20), BC_T_ROW4(c, 24), BC_T_ROW4(c, 28)}

static const float bc_firing_t_s[6][32] = {
    BC_T_ROW(0), BC_T_ROW(1), BC_T_ROW(2), BC_T_ROW(3), BC_T_ROW(4), BC_T_ROW(5)
};

/* dt(c, j) = bc_firing_t_s[c][j] - bc_firing_t_s[c][0], a binary32 subtraction of the binary32
 * values above (step 4 of the epsilon rule), evaluated at translation time (FLT_EVAL_METHOD 0:
 * float operations in float); test_packet checks every epsilon against the rule at run time. */
#define BC_DT_S(c, j) (BC_T_S(c, j) - BC_T_S(c, 0))
#define BC_DT_ROW4(c, j) BC_DT_S(c, j), BC_DT_S(c, (j) + 1), BC_DT_S(c, (j) + 2), BC_DT_S(c, (j) + 3)
#define BC_DT_ROW(c) {BC_DT_ROW4(c, 0), BC_DT_ROW4(c, 4), BC_DT_ROW4(c, 8), BC_DT_ROW4(c, 12), \
                      BC_DT_ROW4(c, 16), BC_DT_ROW4(c, 20), BC_DT_ROW4(c, 24), BC_DT_ROW4(c, 28)}

static const float bc_firing_dt_s[6][32] = {
    BC_DT_ROW(0), BC_DT_ROW(1), BC_DT_ROW(2), BC_DT_ROW(3), BC_DT_ROW(4), BC_DT_ROW(5)
};

/* t(c, j) in 0.1 us: 480*c + 60*floor(j/4) + round(10*pattern[j%4]) (12.6, 24.6, 36.6 -> 13, 25, 37). */
#define BC_T100(c, j) ((uint16_t)(480u * (c) + 60u * ((j) / 4u) + \
                               ((j) % 4u == 0 ? 0u : (j) % 4u == 1 ? 13u : (j) % 4u == 2 ? 25u : 37u)))
#define BC_T100_ROW4(c, j) BC_T100(c, j), BC_T100(c, (j) + 1), BC_T100(c, (j) + 2), BC_T100(c, (j) + 3)
#define BC_T100_ROW(c) {BC_T100_ROW4(c, 0u), BC_T100_ROW4(c, 4u), BC_T100_ROW4(c, 8u), \
                        BC_T100_ROW4(c, 12u), BC_T100_ROW4(c, 16u), BC_T100_ROW4(c, 20u), \
                        BC_T100_ROW4(c, 24u), BC_T100_ROW4(c, 28u)}

static const uint16_t bc_firing_t_100ns_table[6][32] = {
    BC_T100_ROW(0u), BC_T100_ROW(1u), BC_T100_ROW(2u), BC_T100_ROW(3u), BC_T100_ROW(4u),
    BC_T100_ROW(5u)
};

#endif
