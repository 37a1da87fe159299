/* Placeholder until the daemon engineer's pipeline benchmark lands (it overwrites this file). */
#include <stdio.h>

#include "bench.h"

int bc_bench_pipeline_main(int argc, char **argv)
{
    (void)argc;
    (void)argv;
    fprintf(stderr, "beamcal-bench pipeline: not built yet\n");
    return 2;
}
