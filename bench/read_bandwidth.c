/* The bandwidth floor for bench/floors.sh: this core's single-thread read bandwidth over a
 * working set of SIZE bytes, read again and again as the dense layers read their weights each
 * glimpse (AVX2 loads, 8 independent accumulators, 256 bytes an iteration). For each SIZE given
 * (bytes, rounded down to 256), prints `SIZE GB/s`, the best of 7 runs of about 0.1 s each.
 *
 *   cc -O2 -mavx2 -mfma bench/read_bandwidth.c -o runs/read_bandwidth && runs/read_bandwidth 1795072
 */
#include <immintrin.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

static double now(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return t.tv_sec + t.tv_nsec * 1e-9;
}

static float pass(const float *p, long floats) {
    __m256 a0 = _mm256_setzero_ps(), a1 = a0, a2 = a0, a3 = a0, a4 = a0, a5 = a0, a6 = a0, a7 = a0;
    for (long i = 0; i < floats; i += 64) {
        a0 = _mm256_add_ps(a0, _mm256_load_ps(p + i));
        a1 = _mm256_add_ps(a1, _mm256_load_ps(p + i + 8));
        a2 = _mm256_add_ps(a2, _mm256_load_ps(p + i + 16));
        a3 = _mm256_add_ps(a3, _mm256_load_ps(p + i + 24));
        a4 = _mm256_add_ps(a4, _mm256_load_ps(p + i + 32));
        a5 = _mm256_add_ps(a5, _mm256_load_ps(p + i + 40));
        a6 = _mm256_add_ps(a6, _mm256_load_ps(p + i + 48));
        a7 = _mm256_add_ps(a7, _mm256_load_ps(p + i + 56));
    }
    __m256 s = _mm256_add_ps(_mm256_add_ps(_mm256_add_ps(a0, a1), _mm256_add_ps(a2, a3)),
                             _mm256_add_ps(_mm256_add_ps(a4, a5), _mm256_add_ps(a6, a7)));
    float out[8];
    _mm256_storeu_ps(out, s);
    return out[0];
}

int main(int argc, char **argv) {
    if (argc < 2) {
        fprintf(stderr, "usage: %s SIZE_BYTES...\n", argv[0]);
        return 2;
    }
    for (int a = 1; a < argc; a++) {
        long bytes = strtol(argv[a], NULL, 10) / 256 * 256;
        if (bytes < 256 || bytes > (1L << 34)) {
            fprintf(stderr, "error: size %s: want 256 bytes to 16 GiB\n", argv[a]);
            return 2;
        }
        float *p = aligned_alloc(64, bytes);
        if (!p) {
            fprintf(stderr, "error: cannot allocate %ld bytes\n", bytes);
            return 2;
        }
        long floats = bytes / 4;
        for (long i = 0; i < floats; i++) p[i] = (float)(i & 1023) * 1e-3f;
        long reps = 100000000L / bytes + 1; /* about 0.1 GB a run */
        double best = 0.0;
        float sink = 0.0f;
        for (int run = 0; run < 7; run++) {
            double start = now();
            for (long r = 0; r < reps; r++) sink += pass(p, floats);
            double gbs = (double)bytes * reps / (now() - start) / 1e9;
            if (gbs > best) best = gbs;
        }
        printf("%ld %.1f\n", bytes, best);
        if (sink == 12345.0f) printf("unlikely\n");
        free(p);
    }
    return 0;
}
