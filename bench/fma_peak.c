/* The floor for bench/device.sh: this core's single-thread f32 FMA peak with the native engine's
 * instruction set (AVX2 + FMA: 8 lanes, 2 flops per lane per FMA), measured with 12 independent
 * accumulator chains so that latency never binds. Prints GFLOP/s (best of 7 runs).
 *
 *   cc -O2 -mavx2 -mfma bench/fma_peak.c -o runs/fma_peak && runs/fma_peak
 */
#include <immintrin.h>
#include <stdio.h>
#include <time.h>

static double now(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return t.tv_sec + t.tv_nsec * 1e-9;
}

int main(void) {
    const long iterations = 20000000L;
    double best = 0.0;
    for (int run = 0; run < 7; run++) {
        __m256 a[12];
        for (int i = 0; i < 12; i++) a[i] = _mm256_set1_ps(1.0f + i * 1e-3f);
        const __m256 m = _mm256_set1_ps(0.999999f), c = _mm256_set1_ps(1e-7f);
        double start = now();
        for (long k = 0; k < iterations; k++) {
            for (int i = 0; i < 12; i++) a[i] = _mm256_fmadd_ps(a[i], m, c);
            __asm__ volatile("" : "+x"(a[0]), "+x"(a[1]), "+x"(a[2]), "+x"(a[3]), "+x"(a[4]), "+x"(a[5]),
                             "+x"(a[6]), "+x"(a[7]), "+x"(a[8]), "+x"(a[9]), "+x"(a[10]), "+x"(a[11]));
        }
        double seconds = now() - start;
        float sink[8];
        __m256 s = a[0];
        for (int i = 1; i < 12; i++) s = _mm256_add_ps(s, a[i]);
        _mm256_storeu_ps(sink, s);
        double gflops = iterations * 12.0 * 8 * 2 / seconds / 1e9;
        if (gflops > best) best = gflops;
        if (sink[0] == 12345.0f) printf("unlikely\n");
    }
    printf("%.2f\n", best);
    return 0;
}
