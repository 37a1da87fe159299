/* Test only: the AVX-512 intrinsics and mask types the avx512 kernel paths use that SIMD
 * Everywhere 0.7.4 (Debian 12's libsimde-dev) does not have, for the emulated paths
 * (BC_KERNEL_EMULATE_X86 in firmware/src/kernel/bc_kernel_path.c, tests/c/CMakeLists.txt).
 * Included after <simde/x86/avx512.h> with SIMDE_ENABLE_NATIVE_ALIASES; each intrinsic only
 * where SIMDe has no alias of that name, so that a SIMDe that has it uses its own.
 *
 * Each is the Intel Intrinsics Guide's pseudocode written out on the lanes (little-endian
 * lane order, as SIMDe's vector types store them on x86-64 and aarch64), quoted above it.
 * test_kernel_emulated.c checks them against hand-made cases of that definition and against
 * the same operations composed of intrinsics SIMDe does have. */
#ifndef BC_SIMDE_SHIM_H
#define BC_SIMDE_SHIM_H

#include <stdint.h>
#include <string.h>

/* SIMDe 0.7.4 names its mask types simde__mmask* but aliases only the vector types */
#define __mmask16 simde__mmask16
#define __mmask32 simde__mmask32
#define __mmask64 simde__mmask64

/* __mmask32 _mm512_cmpneq_epi16_mask(__m512i a, __m512i b)
 *   FOR j := 0 to 31: i := j*16; k[j] := ( a[i+15:i] != b[i+15:i] ) ? 1 : 0 */
static inline simde__mmask32 bc_shim_mm512_cmpneq_epi16_mask(simde__m512i a, simde__m512i b)
{
    uint16_t x[32], y[32];
    memcpy(x, &a, sizeof x);
    memcpy(y, &b, sizeof y);
    simde__mmask32 k = 0;
    for (unsigned j = 0; j < 32; j++)
        k |= (simde__mmask32)(x[j] != y[j]) << j;
    return k;
}
#ifndef _mm512_cmpneq_epi16_mask
#define _mm512_cmpneq_epi16_mask(a, b) bc_shim_mm512_cmpneq_epi16_mask(a, b)
#endif

/* __mmask16 _mm512_cmpneq_epi32_mask(__m512i a, __m512i b)
 *   FOR j := 0 to 15: i := j*32; k[j] := ( a[i+31:i] != b[i+31:i] ) ? 1 : 0 */
static inline simde__mmask16 bc_shim_mm512_cmpneq_epi32_mask(simde__m512i a, simde__m512i b)
{
    uint32_t x[16], y[16];
    memcpy(x, &a, sizeof x);
    memcpy(y, &b, sizeof y);
    simde__mmask16 k = 0;
    for (unsigned j = 0; j < 16; j++)
        k = (simde__mmask16)(k | (unsigned)(x[j] != y[j]) << j);
    return k;
}
#ifndef _mm512_cmpneq_epi32_mask
#define _mm512_cmpneq_epi32_mask(a, b) bc_shim_mm512_cmpneq_epi32_mask(a, b)
#endif

/* __mmask32 _mm512_test_epi16_mask(__m512i a, __m512i b)
 *   FOR j := 0 to 31: i := j*16; k[j] := ((a[i+15:i] AND b[i+15:i]) != 0) ? 1 : 0
 * SIMDe 0.7.4 has it, but shifts the int 1 into bit 31 (undefined behaviour: UBSan stops the
 * sanitizer build there), so this one replaces it. */
static inline simde__mmask32 bc_shim_mm512_test_epi16_mask(simde__m512i a, simde__m512i b)
{
    uint16_t x[32], y[32];
    memcpy(x, &a, sizeof x);
    memcpy(y, &b, sizeof y);
    simde__mmask32 k = 0;
    for (unsigned j = 0; j < 32; j++)
        k |= (simde__mmask32)((x[j] & y[j]) != 0) << j;
    return k;
}
#undef _mm512_test_epi16_mask
#define _mm512_test_epi16_mask(a, b) bc_shim_mm512_test_epi16_mask(a, b)

/* __m512i _mm512_cvtepu16_epi32(__m256i a)
 *   FOR j := 0 to 15: i := 32*j; k := 16*j; dst[i+31:i] := ZeroExtend32(a[k+15:k]) */
static inline simde__m512i bc_shim_mm512_cvtepu16_epi32(simde__m256i a)
{
    uint16_t x[16];
    uint32_t d[16];
    memcpy(x, &a, sizeof x);
    for (unsigned j = 0; j < 16; j++)
        d[j] = x[j];
    simde__m512i r;
    memcpy(&r, d, sizeof r);
    return r;
}
#ifndef _mm512_cvtepu16_epi32
#define _mm512_cvtepu16_epi32(a) bc_shim_mm512_cvtepu16_epi32(a)
#endif

/* __m512i _mm512_cvtepu8_epi32(__m128i a)
 *   FOR j := 0 to 15: i := 32*j; k := 8*j; dst[i+31:i] := ZeroExtend32(a[k+7:k]) */
static inline simde__m512i bc_shim_mm512_cvtepu8_epi32(simde__m128i a)
{
    uint8_t x[16];
    uint32_t d[16];
    memcpy(x, &a, sizeof x);
    for (unsigned j = 0; j < 16; j++)
        d[j] = x[j];
    simde__m512i r;
    memcpy(&r, d, sizeof r);
    return r;
}
#ifndef _mm512_cvtepu8_epi32
#define _mm512_cvtepu8_epi32(a) bc_shim_mm512_cvtepu8_epi32(a)
#endif

/* __m256i _mm512_cvtepi32_epi16(__m512i a)   (vpmovdw: truncation, not saturation)
 *   FOR j := 0 to 15: i := 32*j; k := 16*j; dst[k+15:k] := Truncate16(a[i+31:i]) */
static inline simde__m256i bc_shim_mm512_cvtepi32_epi16(simde__m512i a)
{
    uint32_t x[16];
    uint16_t d[16];
    memcpy(x, &a, sizeof x);
    for (unsigned j = 0; j < 16; j++)
        d[j] = (uint16_t)x[j];
    simde__m256i r;
    memcpy(&r, d, sizeof r);
    return r;
}
#ifndef _mm512_cvtepi32_epi16
#define _mm512_cvtepi32_epi16(a) bc_shim_mm512_cvtepi32_epi16(a)
#endif

/* __m128i _mm512_cvtepi32_epi8(__m512i a)   (vpmovdb: truncation)
 *   FOR j := 0 to 15: i := 32*j; k := 8*j; dst[k+7:k] := Truncate8(a[i+31:i]) */
static inline simde__m128i bc_shim_mm512_cvtepi32_epi8(simde__m512i a)
{
    uint32_t x[16];
    uint8_t d[16];
    memcpy(x, &a, sizeof x);
    for (unsigned j = 0; j < 16; j++)
        d[j] = (uint8_t)x[j];
    simde__m128i r;
    memcpy(&r, d, sizeof r);
    return r;
}
#ifndef _mm512_cvtepi32_epi8
#define _mm512_cvtepi32_epi8(a) bc_shim_mm512_cvtepi32_epi8(a)
#endif

/* __m512i _mm512_maskz_compress_epi16(__mmask32 k, __m512i a)   (AVX512_VBMI2)
 *   size := 16; m := 0
 *   FOR j := 0 to 31: i := j*16; IF k[j]: dst[m+size-1:m] := a[i+15:i]; m := m + size
 *   dst[511:m] := 0 */
static inline simde__m512i bc_shim_mm512_maskz_compress_epi16(simde__mmask32 k, simde__m512i a)
{
    uint16_t x[32], d[32] = {0};
    memcpy(x, &a, sizeof x);
    unsigned m = 0;
    for (unsigned j = 0; j < 32; j++)
        if ((k >> j) & 1u)
            d[m++] = x[j];
    simde__m512i r;
    memcpy(&r, d, sizeof r);
    return r;
}
#ifndef _mm512_maskz_compress_epi16
#define _mm512_maskz_compress_epi16(k, a) bc_shim_mm512_maskz_compress_epi16(k, a)
#endif

/* __m512i _mm512_maskz_compress_epi8(__mmask64 k, __m512i a)   (AVX512_VBMI2)
 *   size := 8; m := 0
 *   FOR j := 0 to 63: i := j*8; IF k[j]: dst[m+size-1:m] := a[i+7:i]; m := m + size
 *   dst[511:m] := 0 */
static inline simde__m512i bc_shim_mm512_maskz_compress_epi8(simde__mmask64 k, simde__m512i a)
{
    uint8_t x[64], d[64] = {0};
    memcpy(x, &a, sizeof x);
    unsigned m = 0;
    for (unsigned j = 0; j < 64; j++)
        if ((k >> j) & 1u)
            d[m++] = x[j];
    simde__m512i r;
    memcpy(&r, d, sizeof r);
    return r;
}
#ifndef _mm512_maskz_compress_epi8
#define _mm512_maskz_compress_epi8(k, a) bc_shim_mm512_maskz_compress_epi8(k, a)
#endif

#endif
