/* The beamcal-correct command line, run as a process: golden vector CSV, stdout output,
 * usage errors (exit 2), bad table / unreadable capture (exit 1 with a clear message). */
#define _POSIX_C_SOURCE 200809L
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <sys/wait.h>

#include <cmocka.h>

#include "bc_test_util.h"

#ifndef BEAMCAL_BINARY_DIR
#define BEAMCAL_BINARY_DIR "."
#endif
#ifndef BEAMCAL_VECTORS_DIR
#define BEAMCAL_VECTORS_DIR "protocol/vectors"
#endif
#define BIN BEAMCAL_BINARY_DIR "/bin/beamcal-correct"
#define VEC BEAMCAL_VECTORS_DIR
#define TMP BEAMCAL_BINARY_DIR "/tests/tmp_cli"

static char err_text[8192];

/* Runs a shell command with stderr captured into err_text; returns the exit status. */
static int run(const char *fmt, ...)
{
    char cmd[4096], full[4200];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(cmd, sizeof cmd, fmt, ap);
    va_end(ap);
    snprintf(full, sizeof full, "%s 2>%s.err", cmd, TMP);
    const int rc = system(full);
    size_t n = 0;
    uint8_t *e = t_read_file(TMP ".err", &n);
    err_text[0] = '\0';
    if (e) {
        memcpy(err_text, e, n < sizeof err_text - 1 ? n : sizeof err_text - 1);
        err_text[n < sizeof err_text - 1 ? n : sizeof err_text - 1] = '\0';
        free(e);
    }
    return WIFEXITED(rc) ? WEXITSTATUS(rc) : -1;
}

static void compare_csv(const char *got, const char *want)
{
    FILE *a = fopen(got, "r"), *b = fopen(want, "r");
    assert_non_null(a);
    if (b == NULL)
        fail_msg("%s missing: generate the vectors with tools/make_vectors.py", want);
    char la[512], lb[512];
    size_t rows = 0;
    double worst = 0;
    while (fgets(lb, sizeof lb, b)) {
        if (!fgets(la, sizeof la, a))
            fail_msg("%s: only %zu rows, %s has more", got, rows, want);
        if (rows == 0) {
            assert_string_equal(la, lb);
        } else {
            long ia[6], ib[6];
            double xa[3], xb[3];
            assert_int_equal(sscanf(la, "%ld,%ld,%ld,%ld,%ld,%ld,%lf,%lf,%lf", &ia[0], &ia[1],
                                    &ia[2], &ia[3], &ia[4], &ia[5], &xa[0], &xa[1], &xa[2]), 9);
            assert_int_equal(sscanf(lb, "%ld,%ld,%ld,%ld,%ld,%ld,%lf,%lf,%lf", &ib[0], &ib[1],
                                    &ib[2], &ib[3], &ib[4], &ib[5], &xb[0], &xb[1], &xb[2]), 9);
            assert_memory_equal(ia, ib, sizeof ia);
            for (int k = 0; k < 3; k++) {
                assert_true(fabs(xa[k] - xb[k]) <= 1e-4);
                worst = fmax(worst, fabs(xa[k] - xb[k]));
            }
            /* at least 6 decimals */
            const char *dot = strrchr(la, '.');
            assert_true(dot && strlen(dot) >= 7);
        }
        rows++;
    }
    assert_null(fgets(la, sizeof la, a));
    fclose(a);
    fclose(b);
    print_message("%s: %zu rows, max |error| %.3g m\n", want, rows, worst);
}

static void test_golden_pcap_and_pcapng(void **state)
{
    (void)state;
    assert_int_equal(run(BIN " --table " VEC "/tables/factory_sztaki.bcal " VEC
                         "/packets/mixed_malformed.pcap --csv " TMP ".csv"), 0);
    compare_csv(TMP ".csv", VEC "/expected/mixed_malformed__factory_sztaki.csv");
    assert_non_null(strstr(err_text, "bad_length"));
    assert_non_null(strstr(err_text, "points"));
    assert_int_equal(run(BIN " --csv - " VEC "/packets/dual_return.pcapng --table " VEC
                         "/tables/perturbed_eq1.bcal > " TMP ".csv"), 0);
    compare_csv(TMP ".csv", VEC "/expected/dual_return__perturbed_eq1.csv");
    remove(TMP ".csv");
}

static void test_usage_errors(void **state)
{
    (void)state;
    assert_int_equal(run(BIN " --help > /dev/null"), 0);
    assert_int_equal(run(BIN " --bogus"), 2);
    assert_non_null(strstr(err_text, "usage"));
    assert_non_null(strstr(err_text, "--bogus"));
    assert_int_equal(run(BIN " --table " VEC "/tables/identity.bcal"), 2);
    assert_int_equal(run(BIN " --table " VEC "/tables/identity.bcal a.pcap b.pcap --csv -"), 2);
}

static void test_bad_inputs(void **state)
{
    (void)state;
    assert_int_equal(run(BIN " --table " VEC "/tables/bad/nan_parameter.bcal " VEC
                         "/packets/dual_return.pcap --csv /dev/null"), 1);
    assert_non_null(strstr(err_text, "dist_offset_m"));
    assert_non_null(strstr(err_text, "laser 5"));
    assert_int_equal(run(BIN " --table " VEC "/tables/bad/degrees_as_radians.bcal " VEC
                         "/packets/dual_return.pcap --csv /dev/null"), 1);
    assert_non_null(strstr(err_text, "vert_correction_rad"));
    assert_int_equal(run(BIN " --table /nonexistent.bcal " VEC
                         "/packets/dual_return.pcap --csv /dev/null"), 1);
    assert_non_null(strstr(err_text, "/nonexistent.bcal"));
    assert_int_equal(run(BIN " --table " VEC "/tables/identity.bcal " VEC
                         "/tables/identity.bcal --csv /dev/null"), 1);
    assert_non_null(strstr(err_text, "cannot read capture"));
    assert_int_equal(run(BIN " --table " VEC "/tables/identity.bcal /nonexistent.pcap "
                         "--csv /dev/null"), 1);
    /* a capture cut in the middle of a record: partial output, non-zero exit, message */
    size_t n = 0;
    uint8_t *b = t_read_file(VEC "/packets/single_all_lasers.pcap", &n);
    assert_non_null(b);
    FILE *f = fopen(TMP ".pcap", "wb");
    fwrite(b, 1, n - 300, f);
    fclose(f);
    free(b);
    assert_int_equal(run(BIN " --table " VEC "/tables/identity.bcal " TMP ".pcap --csv /dev/null"),
                     1);
    assert_non_null(strstr(err_text, "truncated"));
    remove(TMP ".pcap");
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_golden_pcap_and_pcapng),
        cmocka_unit_test(test_usage_errors),
        cmocka_unit_test(test_bad_inputs),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
