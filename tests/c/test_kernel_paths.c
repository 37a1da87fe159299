/* Every kernel path this library and CPU can run against the generic path, in one process
 * (bc_kernel_init_path), on the same packets and tables: the same number of points in the same
 * order, every integer field (epsilon, range, intensity, laser, block, firing time) and the
 * counters bit-identical; x, y, z bit-identical on the paths without fused multiply-adds
 * (generic, neon) and within TOL_FMA_REL of the point's size on those with them (avx2, and
 * avx512 with clang).
 * Packets: sane single and dual return at 300-1200 rpm, zero ranges 0-60 %, banks at different
 * rotations, wild rotation steps and the wrap at 36000 (the window lookups' fallbacks), both
 * entry points (bc_correct_packet, bc_correct_decoded) and five sets of the optional arrays
 * (all, none, the daemon's, and two partial ones: the avx2 compaction packs intensity, laser
 * and time in its point loop only when all three are asked for). Paths the CPU lacks are listed as not run (their ctest copies are skipped). */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>

#include <cmocka.h>

#include "bc_test_kernel_cmp.h"

static int exact_path(bc_kernel_path_id p)
{
    return p == BC_KERNEL_PATH_GENERIC || p == BC_KERNEL_PATH_NEON;
}

static void check_paths(const bc_table *t, unsigned packets, const char *what)
{
    void *mem_ref = NULL, *mem = aligned_alloc(64, (bc_kernel_size() + 63u) & ~(size_t)63u);
    mem_ref = aligned_alloc(64, (bc_kernel_size() + 63u) & ~(size_t)63u);
    assert_non_null(mem);
    assert_non_null(mem_ref);
    bc_kernel *kref = NULL;
    assert_int_equal(bc_kernel_init_path(mem_ref, bc_kernel_size(), t, BC_KERNEL_PATH_GENERIC, &kref), BC_OK);
    assert_string_equal(bc_kernel_path(kref), "generic");
    for (int p = BC_KERNEL_PATH_GENERIC + 1; p < BC_KERNEL_PATH_COUNT; p++) {
        const bc_kernel_path_id path = (bc_kernel_path_id)p;
        bc_kernel *k = NULL;
        if (!bc_kernel_path_supported(path)) {
            assert_int_equal(bc_kernel_init_path(mem, bc_kernel_size(), t, path, &k), BC_ERR_KERNEL_PATH_UNSUPPORTED);
            print_message("%s: path %s not run (%s)\n", what, bc_kernel_path_name(path),
                          bc_kernel_path_built(path) ? "not supported by this CPU"
                                                     : "not built for this architecture");
            continue;
        }
        assert_int_equal(bc_kernel_init_path(mem, bc_kernel_size(), t, path, &k), BC_OK);
        assert_string_equal(bc_kernel_path(k), bc_kernel_path_name(path));
        double worst = 0;
        for (unsigned n = 0; n < packets; n++) {
            make_packet(n);
            const int config = (int)(n % 5);
            /* every fourth packet with velodyne-decoder's rounded firing angle */
            const bc_azimuth_mode mode = n % 4 == 3 ? BC_AZIMUTH_ROUNDED : BC_AZIMUTH_INTERPOLATED;
            bc_kernel_set_azimuth_mode(kref, mode);
            bc_kernel_set_azimuth_mode(k, mode);
            const double w = compare_packet(kref, k, config, what, bc_kernel_path_name(path),
                                            exact_path(path));
            worst = w > worst ? w : worst;
        }
        print_message("%s: path %s agrees with generic on %u packets, max |dxyz| %.3g m%s\n",
                      what, bc_kernel_path_name(path), packets, worst,
                      exact_path(path) ? " (bit-identical)" : "");
    }
    free(mem);
    free(mem_ref);
}

static void test_factory_fixed(void **state)
{
    (void)state;
    t_case_factory_fixed(check_paths);
}

static void test_eq1_fixed(void **state)
{
    (void)state;
    t_case_eq1_fixed(check_paths);
}

static void test_random_tables_disabled_lasers(void **state)
{
    (void)state;
    t_case_random_tables_disabled_lasers(check_paths);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_factory_fixed),
        cmocka_unit_test(test_eq1_fixed),
        cmocka_unit_test(test_random_tables_disabled_lasers),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
