/* beamcal-bench: `kernel` (bench_kernel.c) and `pipeline` (bench_pipeline.c) modes. */
#ifndef BEAMCAL_BENCH_H
#define BEAMCAL_BENCH_H

int bc_bench_kernel_main(int argc, char **argv);
int bc_bench_pipeline_main(int argc, char **argv);
/* the pipeline's floor stand-in (bench_floor.c), run as `beamcal-bench pipeline --floor-forwarder ...` */
int bc_bench_floor_main(int argc, char **argv);

#endif
