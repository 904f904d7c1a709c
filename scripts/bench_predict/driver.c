#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "napas_ff.h"

static double now_ns(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec * 1e9 + (double)t.tv_nsec;
}

static double cpu_ns(void)
{
    struct timespec t;
    clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &t);
    return (double)t.tv_sec * 1e9 + (double)t.tv_nsec;
}

static int cmp(const void *a, const void *b)
{
    const double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

/* usage: driver inputs.bin n_rows single_chunks batch_repeats */
int main(int argc, char **argv)
{
    const long chunk = 16;
    long n, i, c, k = 0;
    int r, chunks, reps;
    double *w, *out, *ts, *tb, *tc, acc = 0.0;
    FILE *fh;
    if (argc != 5) {
        return 2;
    }
    n = atol(argv[2]);
    chunks = atoi(argv[3]);
    reps = atoi(argv[4]);
    w = malloc(sizeof(double) * 8 * (size_t)n);
    out = malloc(sizeof(double) * (size_t)n);
    ts = malloc(sizeof(double) * (size_t)chunks);
    tb = malloc(sizeof(double) * (size_t)reps);
    tc = malloc(sizeof(double) * (size_t)reps);
    fh = fopen(argv[1], "rb");
    if (!fh || fread(w, sizeof(double), 8 * (size_t)n, fh) != 8 * (size_t)n) {
        return 3;
    }
    fclose(fh);
    for (i = 0; i < n; ++i) { /* warm up */
        acc += napas_ff_predict(w + 8 * i);
    }
    for (c = 0; c < chunks; ++c) {
        const double t0 = now_ns();
        for (i = 0; i < chunk; ++i, k = (k + 1) % n) {
            acc += napas_ff_predict(w + 8 * k);
        }
        ts[c] = (now_ns() - t0) / (double)chunk;
    }
    for (r = 0; r < reps; ++r) {
        const double t0 = now_ns(), c0 = cpu_ns();
        napas_ff_predict_batch(w, n, out);
        tb[r] = (now_ns() - t0) / (double)n;
        tc[r] = (cpu_ns() - c0) / (double)n;
        acc += out[r % n];
    }
    qsort(ts, (size_t)chunks, sizeof(double), cmp);
    qsort(tb, (size_t)reps, sizeof(double), cmp);
    qsort(tc, (size_t)reps, sizeof(double), cmp);
    printf("single_ns %.1f batch_ns %.2f batch_min_ns %.2f batch_cpu_ns %.2f checksum %.17g\n",
           ts[chunks / 2], tb[reps / 2], tb[0], tc[reps / 2], acc);
    return 0;
}
