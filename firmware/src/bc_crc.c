#include "beamcal/bc_table.h"

/* Table-driven reflected CRC-32 (zlib); the table is a compile-time constant expression. */
#define BC_CRC_STEP(c) (((c) & 1u) ? (0xEDB88320u ^ ((c) >> 1)) : ((c) >> 1))
#define BC_CRC_ENTRY(n) \
    BC_CRC_STEP(BC_CRC_STEP(BC_CRC_STEP(BC_CRC_STEP(BC_CRC_STEP(BC_CRC_STEP(BC_CRC_STEP( \
        BC_CRC_STEP((uint32_t)(n)))))))))
#define BC_CRC_4(n) BC_CRC_ENTRY(n), BC_CRC_ENTRY((n) + 1), BC_CRC_ENTRY((n) + 2), \
    BC_CRC_ENTRY((n) + 3)
#define BC_CRC_16(n) BC_CRC_4(n), BC_CRC_4((n) + 4), BC_CRC_4((n) + 8), BC_CRC_4((n) + 12)
#define BC_CRC_64(n) BC_CRC_16(n), BC_CRC_16((n) + 16), BC_CRC_16((n) + 32), BC_CRC_16((n) + 48)

static const uint32_t bc_crc_table[256] = {
    BC_CRC_64(0), BC_CRC_64(64), BC_CRC_64(128), BC_CRC_64(192)
};

uint32_t bc_crc32(const uint8_t *bytes, size_t length)
{
    uint32_t crc = 0xFFFFFFFFu;
    if (bytes == NULL)
        return 0;
    for (size_t i = 0; i < length; i++)
        crc = bc_crc_table[(crc ^ bytes[i]) & 0xFFu] ^ (crc >> 8);
    return crc ^ 0xFFFFFFFFu;
}
