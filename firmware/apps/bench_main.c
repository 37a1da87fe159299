#include <stdio.h>
#include <string.h>

#include "bench.h"

static void usage(FILE *f)
{
    fprintf(f, "usage: beamcal-bench kernel [options]    correction throughput per core\n"
               "       beamcal-bench pipeline [options]  daemon over loopback\n"
               "       beamcal-bench MODE --help\n");
}

int main(int argc, char **argv)
{
    if (argc < 2 || strcmp(argv[1], "--help") == 0 || strcmp(argv[1], "-h") == 0) {
        usage(argc < 2 ? stderr : stdout);
        return argc < 2 ? 2 : 0;
    }
    if (strcmp(argv[1], "kernel") == 0)
        return bc_bench_kernel_main(argc - 1, argv + 1);
    if (strcmp(argv[1], "pipeline") == 0)
        return bc_bench_pipeline_main(argc - 1, argv + 1);
    fprintf(stderr, "beamcal-bench: unknown mode '%s'\n", argv[1]);
    usage(stderr);
    return 2;
}
