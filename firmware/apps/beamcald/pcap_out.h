/* --out-pcap: the corrected stream as UDP/IPv4 frames in a pcap (libpcap writer). */
#ifndef BCD_PCAP_OUT_H
#define BCD_PCAP_OUT_H

#include <stddef.h>
#include <stdint.h>

#include "beamcal/bc_stream.h"
#include "options.h"
#include "stats.h"

typedef struct bcd_pcap_out bcd_pcap_out;

/* dst: where the frames say they go (first --forward, or 127.0.0.1:2369). NULL on error (logged). */
bcd_pcap_out *bcd_pcap_out_open(const char *path, const bcd_addr *dst);
/* Write every closed datagram of enc; frame time = the datagram's receive_time_ns. */
void bcd_pcap_out_write(bcd_pcap_out *out, const bc_stream_encoder *enc, bcd_counters *c);
/* Flushes and closes; -1 (message printed, pcap_write_errors >= 1) if anything failed. */
int bcd_pcap_out_close(bcd_pcap_out *out, bcd_counters *c);

#endif
