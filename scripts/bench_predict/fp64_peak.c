#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
/* 12 independent chains of 8-lane double multiply-adds (GCC/clang vector extension; one
 * AVX-512 register per chain where the CPU has it): the FP64 FMA throughput of one core. */
typedef double v8 __attribute__((vector_size(64)));

static double now(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec + (double)t.tv_nsec * 1e-9;
}

int main(int argc, char **argv)
{
    const long n = argc > 1 ? atol(argv[1]) : 100000000L;
    const double one = 1.0 + (double)argc * 1e-300; /* not a compile-time constant */
    v8 a0 = {one, one, one, one, one, one, one, one};
    v8 a1 = a0, a2 = a0, a3 = a0, a4 = a0, a5 = a0, a6 = a0, a7 = a0, a8 = a0, a9 = a0;
    v8 a10 = a0, a11 = a0, s;
    const v8 m = a0 * 0.999999999, c = a0 * 1e-9;
    double t0, t, sum = 0.0;
    long i;
    int l;
    t0 = now();
    for (i = 0; i < n; ++i) {
        a0 = a0 * m + c; a1 = a1 * m + c; a2 = a2 * m + c; a3 = a3 * m + c;
        a4 = a4 * m + c; a5 = a5 * m + c; a6 = a6 * m + c; a7 = a7 * m + c;
        a8 = a8 * m + c; a9 = a9 * m + c; a10 = a10 * m + c; a11 = a11 * m + c;
    }
    t = now() - t0;
    s = a0 + a1 + a2 + a3 + a4 + a5 + a6 + a7 + a8 + a9 + a10 + a11;
    for (l = 0; l < 8; ++l) {
        sum += s[l];
    }
    printf("gflops %.3f checksum %.17g\n", (double)n * 12 * 8 * 2 / t / 1e9, sum);
    return 0;
}
