/* The speed baseline of issue 21: a straightforward hand-vectorised C loop of the So, Kent & Grill (2012) network
 * (docs/bgm.md), written as one would without tuning: the literal formulas of dbsope/bgm/reference.py, one brain at
 * a time, the 10 cells of a nucleus as the `omp simd` loop, built with -O3 -march=native -ffast-math so gcc calls
 * libmvec's exp across the cells (8 lanes on AVX-512, 4 on AVX2, and a remainder). It exports the kernel's ABI
 * (bgm_run, see dbsope/bgm/kernel.c), so benchmarks/bgm_speed.py drives it through dbsope.bgm.BrainBatch with the
 * same brains, SMC trains and DBS. Not used by the package; never bit-identical to the kernel (-ffast-math). */
#include <math.h>
#include <stdint.h>

#define NC 10
#define NVAR 24
enum { TH_V, TH_H, TH_R, STN_V, STN_N, STN_H, STN_R, STN_C, STN_CA, STN_S, STN_Z,
       GPE_V, GPE_N, GPE_H, GPE_R, GPE_CA, GPE_S, GPI_V, GPI_N, GPI_H, GPI_R, GPI_CA, GPI_S, GPI_Z };

const char *dbsope_kernel_source_id(void) { return "c-baseline"; }

static inline double sig(double x) { return 1.0 / (1.0 + exp(-x)); }

static inline double pulse_at(int64_t i, const int64_t *on, int64_t n, int64_t *ptr, int64_t *last, int64_t width,
                              double amp) {
    while (*ptr < n && on[*ptr] <= i) { *last = on[*ptr]; ++*ptr; }
    return (i >= *last && i < *last + width) ? amp : 0.0;
}

static int64_t run_brain(int64_t n_steps, int64_t k0, double dt, double *x, const double *iapp,
                         int64_t *smc_last, const int64_t *smc_on, int64_t n_smc,
                         int64_t *dbs_last, const int64_t *dbs_on, int64_t n_dbs,
                         double smc_amp, int64_t smc_width, double dbs_amp, int64_t dbs_width,
                         double *gpi_acc, float *gpi_out, int64_t block_steps,
                         int32_t *spk_step, int16_t *spk_cell, int64_t *spk_count, int64_t spk_cap,
                         const int32_t *rec_idx, int64_t n_rec, float *rec_out) {
#define X(v) (x + (v) * NC)
    const double *iSTN = iapp, *iGPE = iapp + NC, *iGPI = iapp + 2 * NC;
    const double u_stn = 0.43 * M_E / 5.0 / dt, u_gpi = 0.3 * M_E / 5.0 / dt, sig_m4 = sig(-4.0);
    int64_t smc_ptr = 0, dbs_ptr = 0, n_spk = *spk_count, block = 0;
    for (int64_t k = 0; k < n_steps; ++k) {
        const int64_t inew = k0 + k + 1;
        double old[4][NC], sg[NC], g2s[NC], s2g[NC], g2g[NC], nw[NVAR][NC];
        for (int j = 0; j < NC; ++j) {
            g2s[j] = 0.5 * (X(GPE_S)[j] + X(GPE_S)[(j + 1) % NC]);
            s2g[j] = 0.15 * (X(STN_S)[j] + X(STN_S)[(j + NC - 1) % NC]);
            g2g[j] = 0.5 * (X(GPE_S)[(j + 1) % NC] + X(GPE_S)[(j + NC - 2) % NC]);
            old[0][j] = X(TH_V)[j]; old[1][j] = X(STN_V)[j]; old[2][j] = X(GPE_V)[j]; old[3][j] = X(GPI_V)[j];
            sg[j] = X(GPI_S)[j];
        }
        const double ismc = pulse_at(inew, smc_on, n_smc, &smc_ptr, smc_last, smc_width, smc_amp);
        const double idbs = pulse_at(inew, dbs_on, n_dbs, &dbs_ptr, dbs_last, dbs_width, dbs_amp);
#pragma omp simd
        for (int j = 0; j < NC; ++j) { /* TH */
            const double V = X(TH_V)[j], h = X(TH_H)[j], r = X(TH_R)[j];
            const double minf = sig((V + 37) / 7), pinf = sig((V + 60) / 6.2);
            const double hinf = sig(-(V + 41) / 4), rinf = sig(-(V + 84) / 4);
            const double ah = 0.128 * exp(-(V + 46) / 18), bh = 4 * sig((V + 23) / 5);
            const double tauh = 1 / (ah + bh), taur = 0.15 * (28 + exp(-(V + 25) / 10.5));
            const double kk = 0.75 * (1 - h);
            const double I = 0.05 * (V + 70) + 3 * minf * minf * minf * h * (V - 50) + 5 * kk * kk * kk * kk * (V + 75)
                             + 5 * pinf * pinf * r * V + 0.112 * (V + 85) * sg[j];
            nw[TH_V][j] = V + dt * (-I + ismc);
            nw[TH_H][j] = h + dt * (hinf - h) / tauh;
            nw[TH_R][j] = r + dt * (rinf - r) / taur;
        }
#pragma omp simd
        for (int j = 0; j < NC; ++j) { /* STN */
            const double V = X(STN_V)[j], n = X(STN_N)[j], h = X(STN_H)[j], r = X(STN_R)[j], c = X(STN_C)[j];
            const double ca = X(STN_CA)[j];
            const double minf = sig((V + 30) / 15), ainf = sig((V + 63) / 7.8), binf = sig((r - 0.4) / 0.1) - sig_m4;
            const double ninf = sig((V + 32) / 8), hinf = sig(-(V + 39) / 3.1);
            const double rinf = sig(-(V + 67) / 2), cinf = sig((V + 20) / 8);
            const double taun = 1 + 100 * sig(-(V + 80) / 26), tauc = 1 + 10 * sig(-(V + 80) / 26);
            const double tauh = 1 + 500 * sig(-(V + 57) / 3), taur = 7.1 + 17.5 * sig(-(V - 68) / 2.2);
            const double IT = 0.5 * ainf * ainf * ainf * binf * binf * (V - 140), ICa = 2 * c * c * (V - 140);
            const double I = 2.25 * (V + 60) + 45 * n * n * n * n * (V + 80) + 37 * minf * minf * minf * h * (V - 55)
                             + IT + ICa + 20 * (V + 80) * ca / (ca + 15) + g2s[j] * (V + 85);
            nw[STN_V][j] = V + dt * (-I + iSTN[j] + idbs);
            nw[STN_N][j] = n + dt * 0.75 * (ninf - n) / taun;
            nw[STN_H][j] = h + dt * 0.75 * (hinf - h) / tauh;
            nw[STN_R][j] = r + dt * 0.2 * (rinf - r) / taur;
            nw[STN_C][j] = c + dt * 0.08 * (cinf - c) / tauc;
            nw[STN_CA][j] = ca + dt * 3.75e-5 * (-ICa - IT - 22.5 * ca);
        }
        for (int u = 0; u < 2; ++u) { /* GPe, GPi */
            const int o = u ? GPI_V : GPE_V;
            const double *ip = u ? iGPI : iGPE;
#pragma omp simd
            for (int j = 0; j < NC; ++j) {
                const double V = X(o)[j], n = X(o + 1)[j], h = X(o + 2)[j], r = X(o + 3)[j], ca = X(o + 4)[j];
                const double minf = sig((V + 37) / 10), ainf = sig((V + 57) / 2), sinf = sig((V + 35) / 2);
                const double ninf = sig((V + 50) / 14), hinf = sig(-(V + 58) / 12);
                const double tau = 0.05 + 0.27 * sig(-(V + 40) / 12), rinf = sig(-(V + 70) / 2);
                const double ICa = 0.15 * sinf * sinf * (V - 120), IT = 0.5 * ainf * ainf * ainf * r * (V - 120);
                const double I = 0.1 * (V + 65) + 30 * n * n * n * n * (V + 80) + 120 * minf * minf * minf * h * (V - 55)
                                 + IT + ICa + 10 * (V + 80) * ca / (ca + 10) + s2g[j] * V + g2g[j] * (V + 85);
                nw[o][j] = V + dt * (-I + ip[j]);
                nw[o + 1][j] = n + dt * 0.1 * (ninf - n) / tau;
                nw[o + 2][j] = h + dt * 0.05 * (hinf - h) / tau;
                nw[o + 3][j] = r + dt * (rinf - r) / 30.0;
                nw[o + 4][j] = ca + dt * 1e-4 * (-ICa - IT - 15 * ca);
                if (!u) {
                    const double s = X(GPE_S)[j];
                    X(GPE_S)[j] = s + dt * (2 * (1 - s) * sig((V - 20 + 57) / 2) - 0.04 * s);
                }
            }
        }
        for (int v = TH_V; v <= GPI_CA; ++v) {
            if (v == STN_S || v == STN_Z || v == GPE_S) continue;
            for (int j = 0; j < NC; ++j) X(v)[j] = nw[v][j];
        }
        for (int j = 0; j < NC; ++j) { /* alpha synapses */
            const double us = (old[1][j] < -10 && X(STN_V)[j] > -10) ? u_stn : 0.0;
            const double ss = X(STN_S)[j] + dt * X(STN_Z)[j];
            X(STN_Z)[j] += dt * (us - 2 * X(STN_Z)[j] / 5.0 - ss / 25.0);
            X(STN_S)[j] = ss;
            const double ug = (old[3][j] < -10 && X(GPI_V)[j] > -10) ? u_gpi : 0.0;
            const double sgi = X(GPI_S)[j] + dt * X(GPI_Z)[j];
            X(GPI_Z)[j] += dt * (ug - 2 * X(GPI_Z)[j] / 5.0 - sgi / 25.0);
            X(GPI_S)[j] = sgi;
        }
        const int vrow[4] = {TH_V, STN_V, GPE_V, GPI_V};
        for (int u = 0; u < 4; ++u) {
            const double thr = u ? -10.0 : -40.0;
            for (int j = 0; j < NC; ++j)
                if (old[u][j] < thr && X(vrow[u])[j] > thr) {
                    if (n_spk >= spk_cap) return -2;
                    spk_step[n_spk] = (int32_t)(k + 1);
                    spk_cell[n_spk] = (int16_t)(u * NC + j);
                    ++n_spk;
                }
        }
        for (int j = 0; j < NC; ++j) gpi_acc[j] += X(GPI_V)[j];
        for (int64_t q = 0; q < n_rec; ++q) rec_out[k * n_rec + q] = (float)X(vrow[rec_idx[q] / NC])[rec_idx[q] % NC];
        if (inew % block_steps == 0) {
            for (int j = 0; j < NC; ++j) { gpi_out[block * NC + j] = (float)(gpi_acc[j] / block_steps); gpi_acc[j] = 0; }
            ++block;
        }
    }
    *spk_count = n_spk;
    return -1;
#undef X
}

int64_t bgm_run(int64_t n_brains, int64_t n_steps, int64_t k0, double dt, double *state, const double *iapp,
                int64_t *smc_last, const int64_t *smc_on, const int64_t *smc_ptr,
                int64_t *dbs_last, const int64_t *dbs_on, const int64_t *dbs_ptr,
                double smc_amp, int64_t smc_width, double dbs_amp, int64_t dbs_width,
                double *gpi_acc, float *gpi_out, int64_t n_blocks, int64_t block_steps,
                int32_t *spk_step, int16_t *spk_cell, int64_t *spk_count, int64_t spk_cap,
                const int32_t *rec_idx, int64_t n_rec, float *rec_out, int64_t *err, int n_threads) {
    int64_t failed = 0;
#pragma omp parallel for schedule(static) num_threads(n_threads) reduction(+ : failed)
    for (int64_t b = 0; b < n_brains; ++b) {
        err[b] = run_brain(n_steps, k0, dt, state + b * NVAR * NC, iapp + b * 3 * NC,
                           smc_last + b, smc_on + smc_ptr[b], smc_ptr[b + 1] - smc_ptr[b],
                           dbs_last + b, dbs_on + dbs_ptr[b], dbs_ptr[b + 1] - dbs_ptr[b],
                           smc_amp, smc_width, dbs_amp, dbs_width, gpi_acc + b * NC, gpi_out + b * n_blocks * NC,
                           block_steps, spk_step + b * spk_cap, spk_cell + b * spk_cap, spk_count + b, spk_cap,
                           rec_idx, n_rec, n_rec ? rec_out + b * n_steps * n_rec : rec_out);
        failed += (err[b] != -1);
    }
    return failed;
}
