/* Linux UDP segmentation / receive offload socket options, for libc headers that predate them
 * (UDP_SEGMENT: Linux 4.18, UDP_GRO: 5.0). Used by beamcald and beamcal-bench pipeline. */
#ifndef BEAMCAL_UDP_OFFLOAD_H
#define BEAMCAL_UDP_OFFLOAD_H

#include <netinet/udp.h>

#ifndef UDP_SEGMENT
#define UDP_SEGMENT 103
#endif
#ifndef UDP_GRO
#define UDP_GRO 104
#endif
#ifndef SOL_UDP
#define SOL_UDP 17
#endif

#endif
