/* Compiled hot loop of the So, Kent & Grill (2012) basal-ganglia network with DBS (spec: docs/bgm.md).
 *
 * One call advances B independent brains by n_steps forward-Euler steps of dt ms, brains in parallel
 * (OpenMP, static schedule: a brain's arithmetic never depends on the thread or the batch it runs in).
 * Inside a brain the 10 cells of each nucleus are the innermost, contiguous, `omp simd` loop, so gcc calls
 * glibc's vector exp (libmvec) on 4 or 8 cells at once; that is where the speed comes from.
 *
 * Update order (bgm.md §6): every rate and current from the old state (synaptic s included); inputs at the new
 * index; V, gates and Ca advanced; GPe s from the old V; STN/GPi alpha synapses after the crossing test.
 */
#include <math.h>
#include <stdint.h>
#include <string.h>
#ifdef _OPENMP
#include <omp.h>
#endif

#pragma omp declare simd notinbranch
extern double exp(double);

#define NC 10
enum {
    TH_V, TH_H, TH_R,
    STN_V, STN_N, STN_H, STN_R, STN_C, STN_CA, STN_S, STN_Z,
    GPE_V, GPE_N, GPE_H, GPE_R, GPE_CA, GPE_S,
    GPI_V, GPI_N, GPI_H, GPI_R, GPI_CA, GPI_S, GPI_Z,
    NVAR
};

#define ERR_OK (-1)
#define ERR_SPIKE_OVERFLOW (-2)

static const double ALPHA_TAU_MS = 5.0;
static const double E_NUMBER = 2.718281828459045;

const char *dbsope_kernel_source_id(void) { return DBSOPE_SOURCE_ID; }

/* The pulse of the latest onset <= i covers indices [onset, onset + width). Onsets are sorted; an onset passed
 * to two consecutive calls (the window edge) is consumed twice, harmlessly. */
static inline double pulse_at(int64_t i, const int64_t *onsets, int64_t n_onsets, int64_t *ptr, int64_t *last,
                              int64_t width, double amp) {
    while (*ptr < n_onsets && onsets[*ptr] <= i) { *last = onsets[*ptr]; ++*ptr; }
    return (i >= *last && i < *last + width) ? amp : 0.0;
}

/* Exact identities cut the exp() count from 32 to 23 per cell-step: sigmoids with the same slope share one
 * exp (e.g. GP: σ((V+57)/2), σ((V+35)/2), σ(−(V+70)/2) and the GPe synapse's σ((V+37)/2) all come from
 * E = exp(−(V+57)/2)), and each time constant's reciprocal is one quotient. Pairs of reciprocals share one
 * division (1/a = b/(ab)). Results agree with the literal formulas of reference.py to rounding (tested). */
#define NP 12 /* lanes per nucleus: 10 cells + 2 idle lanes, so every simd loop is 3 full AVX2 vectors */

#pragma omp declare simd
static inline void recip2(double a, double b, double *ia, double *ib) {
    const double t = 1.0 / (a * b);
    *ia = b * t;
    *ib = a * t;
}

static int64_t run_brain(int64_t n_steps, int64_t k0, double dt, double *restrict xout, const double *restrict iapp,
                         int64_t *smc_last, const int64_t *smc_on, int64_t n_smc,
                         int64_t *dbs_last, const int64_t *dbs_on, int64_t n_dbs,
                         double smc_amp, int64_t smc_width, double dbs_amp, int64_t dbs_width,
                         double *restrict gpi_acc, float *restrict gpi_out, int64_t block_steps,
                         int32_t *restrict spk_step, int16_t *restrict spk_cell, int64_t *spk_count, int64_t spk_cap,
                         const int32_t *rec_idx, int64_t n_rec, float *restrict rec_out) {
    /* the brain's state in padded lanes; idle lanes 10, 11 copy cells 0, 1 and evolve without synaptic input */
    double x[NVAR][NP] __attribute__((aligned(64)));
    double ia[3][NP] __attribute__((aligned(64)));
    for (int v = 0; v < NVAR; ++v)
        for (int j = 0; j < NP; ++j) x[v][j] = xout[v * NC + (j % NC)];
    for (int v = 0; v < 3; ++v)
        for (int j = 0; j < NP; ++j) ia[v][j] = iapp[v * NC + (j % NC)];
    double *thV = x[TH_V], *thH = x[TH_H], *thR = x[TH_R];
    double *snV = x[STN_V], *snN = x[STN_N], *snH = x[STN_H], *snR = x[STN_R];
    double *snC = x[STN_C], *snCa = x[STN_CA], *snS = x[STN_S], *snZ = x[STN_Z];
    double *geV = x[GPE_V], *geN = x[GPE_N], *geH = x[GPE_H], *geR = x[GPE_R], *geCa = x[GPE_CA], *geS = x[GPE_S];
    double *giV = x[GPI_V], *giN = x[GPI_N], *giH = x[GPI_H], *giR = x[GPI_R], *giCa = x[GPI_CA];
    double *giS = x[GPI_S], *giZ = x[GPI_Z];
    const double *iSTN = ia[0], *iGPE = ia[1], *iGPI = ia[2];

    const double sig_m4 = 1.0 / (1.0 + exp(4.0));
    const double c_th_r = exp(43.0 / 4.0), c_stn_c = exp(12.0 / 8.0);
    const double c_gp_s = exp(11.0), c_gp_syn = exp(10.0), c_gp_r = exp(6.5), c_gp_tau = exp(-18.0 / 12.0);
    const double u_stn = 0.43 * E_NUMBER / ALPHA_TAU_MS / dt, u_gpi = 0.3 * E_NUMBER / ALPHA_TAU_MS / dt;
    const double a1 = 2.0 / ALPHA_TAU_MS, a2 = 1.0 / (ALPHA_TAU_MS * ALPHA_TAU_MS);
    static const int nxt[NC] = {1, 2, 3, 4, 5, 6, 7, 8, 9, 0}, prv[NC] = {9, 0, 1, 2, 3, 4, 5, 6, 7, 8};
    static const int prv2[NC] = {8, 9, 0, 1, 2, 3, 4, 5, 6, 7};
    int64_t smc_ptr = 0, dbs_ptr = 0, n_spk = *spk_count, block = 0;
    double old[4][NC], gpe2stn[NP] __attribute__((aligned(64))) = {0}, stn2gp[NP] __attribute__((aligned(64))) = {0};
    double gpe2gp[NP] __attribute__((aligned(64))) = {0}, gpiS_old[NP] __attribute__((aligned(64)));

    for (int64_t k = 0; k < n_steps; ++k) {
        const int64_t inew = k0 + k + 1;
        for (int j = 0; j < NC; ++j) {
            gpe2stn[j] = 0.5 * (geS[j] + geS[nxt[j]]);
            stn2gp[j] = 0.15 * (snS[j] + snS[prv[j]]);
            gpe2gp[j] = 0.5 * (geS[nxt[j]] + geS[prv2[j]]);
            old[0][j] = thV[j]; old[1][j] = snV[j]; old[2][j] = geV[j]; old[3][j] = giV[j];
        }
        for (int j = 0; j < NP; ++j) gpiS_old[j] = (j < NC) ? giS[j] : 0.0;
        const double ismc = pulse_at(inew, smc_on, n_smc, &smc_ptr, smc_last, smc_width, smc_amp);
        const double idbs = pulse_at(inew, dbs_on, n_dbs, &dbs_ptr, dbs_last, dbs_width, dbs_amp);

#pragma omp simd aligned(thV, thH, thR, gpiS_old : 32)
        for (int j = 0; j < NP; ++j) { /* TH, bgm.md §1.1 */
            const double V = thV[j], h = thH[j], r = thR[j];
            const double Em = exp(-(V + 37.0) / 7.0), Ep = exp(-(V + 60.0) / 6.2);
            const double Eh = exp((V + 41.0) / 4.0), Eb = exp(-(V + 23.0) / 5.0);
            const double ah = 0.128 * exp(-(V + 46.0) / 18.0), taur = 0.15 * (28.0 + exp(-(V + 25.0) / 10.5));
            double minf, pinf, hinf, rinf, sb, itaur;
            recip2(1.0 + Em, 1.0 + Ep, &minf, &pinf);
            recip2(1.0 + Eh, 1.0 + Eh * c_th_r, &hinf, &rinf);
            recip2(1.0 + Eb, taur, &sb, &itaur);
            const double bh = 4.0 * sb;
            const double kk = 0.75 * (1.0 - h), k2 = kk * kk;
            const double IL = 0.05 * (V + 70.0), INa = 3.0 * minf * minf * minf * h * (V - 50.0);
            const double IK = 5.0 * k2 * k2 * (V + 75.0), IT = 5.0 * pinf * pinf * r * V;
            const double Isyn = 0.112 * (V + 85.0) * gpiS_old[j];
            thV[j] = V + dt * (-IL - INa - IK - IT - Isyn + ismc);
            thH[j] = h + dt * (hinf - h) * (ah + bh);
            thR[j] = r + dt * (rinf - r) * itaur;
        }
#pragma omp simd aligned(snV, snN, snH, snR, snC, snCa, gpe2stn, iSTN : 32)
        for (int j = 0; j < NP; ++j) { /* STN, bgm.md §1.2 */
            const double V = snV[j], n = snN[j], h = snH[j], r = snR[j], c = snC[j], ca = snCa[j];
            const double Em = exp(-(V + 30.0) / 15.0), Ea = exp(-(V + 63.0) / 7.8), Eb = exp(-(r - 0.4) / 0.1);
            const double En = exp(-(V + 32.0) / 8.0), Eh = exp((V + 39.0) / 3.1), Er = exp((V + 67.0) / 2.0);
            const double Eth = exp((V + 57.0) / 3.0), Etr = exp((V - 68.0) / 2.2), E80 = exp((V + 80.0) / 26.0);
            double minf, ainf, sb, ninf, cinf, hinf, rinf, itaun, itauc, itauh, itaur, ica;
            recip2(1.0 + Em, 1.0 + Ea, &minf, &ainf);
            recip2(1.0 + Eb, 1.0 + En, &sb, &ninf);
            recip2(1.0 + En * c_stn_c, 1.0 + Eh, &cinf, &hinf);
            recip2(1.0 + Er, 101.0 + E80, &rinf, &itaun);
            recip2(11.0 + E80, 501.0 + Eth, &itauc, &itauh);
            recip2(24.6 + 7.1 * Etr, ca + 15.0, &itaur, &ica);
            itaun *= 1.0 + E80; itauc *= 1.0 + E80; itauh *= 1.0 + Eth; itaur *= 1.0 + Etr;
            const double binf = sb - sig_m4, n2 = n * n;
            const double IL = 2.25 * (V + 60.0), IK = 45.0 * n2 * n2 * (V + 80.0);
            const double INa = 37.0 * minf * minf * minf * h * (V - 55.0);
            const double IT = 0.5 * ainf * ainf * ainf * binf * binf * (V - 140.0);
            const double ICa = 2.0 * c * c * (V - 140.0), IAHP = 20.0 * (V + 80.0) * ca * ica;
            const double Isyn = (V + 85.0) * gpe2stn[j];
            snV[j] = V + dt * (-IL - IK - INa - IT - ICa - IAHP - Isyn + iSTN[j] + idbs);
            snN[j] = n + dt * 0.75 * (ninf - n) * itaun;
            snH[j] = h + dt * 0.75 * (hinf - h) * itauh;
            snR[j] = r + dt * 0.2 * (rinf - r) * itaur;
            snC[j] = c + dt * 0.08 * (cinf - c) * itauc;
            snCa[j] = ca + dt * 3.75e-5 * (-ICa - IT - 22.5 * ca);
        }
#define GP_STEP(Vp, Np, Hp, Rp, CAp, Ip, SYNp)                                                                   \
    {                                                                                                            \
        const double V = Vp[j], n = Np[j], h = Hp[j], r = Rp[j], ca = CAp[j];                                    \
        const double Em = exp(-(V + 37.0) / 10.0), Ea = exp(-(V + 57.0) / 2.0);                                  \
        const double En = exp(-(V + 50.0) / 14.0), Eh = exp((V + 58.0) / 12.0), Et = Eh * c_gp_tau;             \
        double minf, ainf, sinf, rinf, ninf, hinf, itau, ica;                                                    \
        recip2(1.0 + Em, 1.0 + Ea, &minf, &ainf);                                                                \
        recip2(1.0 + Ea * c_gp_s, Ea + c_gp_r, &sinf, &rinf);                                                    \
        recip2(1.0 + En, 1.0 + Eh, &ninf, &hinf);                                                                \
        recip2(0.32 + 0.05 * Et, ca + 10.0, &itau, &ica);                                                        \
        rinf *= Ea; itau *= 1.0 + Et;                                                                            \
        const double n2 = n * n;                                                                                 \
        const double IL = 0.1 * (V + 65.0), IK = 30.0 * n2 * n2 * (V + 80.0);                                    \
        const double INa = 120.0 * minf * minf * minf * h * (V - 55.0);                                         \
        const double IT = 0.5 * ainf * ainf * ainf * r * (V - 120.0), ICa = 0.15 * sinf * sinf * (V - 120.0);  \
        const double IAHP = 10.0 * (V + 80.0) * ca * ica;                                                        \
        const double Isyn = V * stn2gp[j] + (V + 85.0) * gpe2gp[j];                                              \
        Vp[j] = V + dt * (-IL - IK - INa - IT - ICa - IAHP - Isyn + Ip[j]);                                      \
        Np[j] = n + dt * 0.1 * (ninf - n) * itau;                                                                \
        Hp[j] = h + dt * 0.05 * (hinf - h) * itau;                                                               \
        Rp[j] = r + dt * (rinf - r) / 30.0;                                                                      \
        CAp[j] = ca + dt * 1e-4 * (-ICa - IT - 15.0 * ca);                                                       \
        SYNp                                                                                                     \
    }
#pragma omp simd aligned(geV, geN, geH, geR, geCa, geS, stn2gp, gpe2gp, iGPE : 32)
        for (int j = 0; j < NP; ++j) /* GPe, bgm.md §1.3; s from the old V: σ((V−20+57)/2) = 1/(1 + e^10·Ea) */
            GP_STEP(geV, geN, geH, geR, geCa, iGPE,
                    geS[j] += dt * (2.0 * (1.0 - geS[j]) / (1.0 + c_gp_syn * Ea) - 0.04 * geS[j]);)
#pragma omp simd aligned(giV, giN, giH, giR, giCa, stn2gp, gpe2gp, iGPI : 32)
        for (int j = 0; j < NP; ++j) /* GPi, bgm.md §1.4: GPe intrinsics, the same synaptic drive formula */
            GP_STEP(giV, giN, giH, giR, giCa, iGPI, ;)
#undef GP_STEP
        for (int j = 0; j < NC; ++j) { /* alpha synapses, bgm.md §2 */
            const double us = (old[1][j] < -10.0 && snV[j] > -10.0) ? u_stn : 0.0;
            const double ss = snS[j] + dt * snZ[j];
            snZ[j] += dt * (us - a1 * snZ[j] - a2 * ss);
            snS[j] = ss;
            const double ug = (old[3][j] < -10.0 && giV[j] > -10.0) ? u_gpi : 0.0;
            const double sg = giS[j] + dt * giZ[j];
            giZ[j] += dt * (ug - a1 * giZ[j] - a2 * sg);
            giS[j] = sg;
        }

        /* recording: spikes of all 40 cells, GPi 1-kHz block means, optional full-rate voltages */
        const double *vnew[4] = {thV, snV, geV, giV};
        for (int u = 0; u < 4; ++u) {
            const double thr = (u == 0) ? -40.0 : -10.0;
            for (int j = 0; j < NC; ++j) {
                if (old[u][j] < thr && vnew[u][j] > thr) {
                    if (n_spk >= spk_cap) return ERR_SPIKE_OVERFLOW;
                    spk_step[n_spk] = (int32_t)(k + 1);
                    spk_cell[n_spk] = (int16_t)(u * NC + j);
                    ++n_spk;
                }
            }
        }
        for (int j = 0; j < NC; ++j) gpi_acc[j] += giV[j];
        for (int64_t q = 0; q < n_rec; ++q) {
            const int32_t c = rec_idx[q];
            rec_out[k * n_rec + q] = (float)vnew[c / NC][c % NC];
        }
        if (inew % block_steps == 0) {
            for (int j = 0; j < NC; ++j) {
                gpi_out[block * NC + j] = (float)(gpi_acc[j] / (double)block_steps);
                gpi_acc[j] = 0.0;
            }
            ++block;
            int finite = 1;
            for (int v = 0; v < NVAR; ++v)
                for (int j = 0; j < NC; ++j) finite &= isfinite(x[v][j]);
            if (!finite) { *spk_count = n_spk; return inew; }
        }
    }
    for (int v = 0; v < NVAR; ++v)
        for (int j = 0; j < NC; ++j) xout[v * NC + j] = x[v][j];
    *spk_count = n_spk;
    int finite = 1;
    for (int v = 0; v < NVAR * NC; ++v) finite &= isfinite(xout[v]);
    return finite ? ERR_OK : k0 + n_steps;
}

/* Advance B brains; returns the number of brains that failed. err[b] = -1 (ok), -2 (spike buffer overflow) or the
 * absolute step index at which brain b's state was first seen non-finite. All per-brain arrays are C-contiguous. */
int64_t bgm_run(int64_t n_brains, int64_t n_steps, int64_t k0, double dt,
                double *state, const double *iapp,
                int64_t *smc_last, const int64_t *smc_on, const int64_t *smc_ptr,
                int64_t *dbs_last, const int64_t *dbs_on, const int64_t *dbs_ptr,
                double smc_amp, int64_t smc_width, double dbs_amp, int64_t dbs_width,
                double *gpi_acc, float *gpi_out, int64_t n_blocks, int64_t block_steps,
                int32_t *spk_step, int16_t *spk_cell, int64_t *spk_count, int64_t spk_cap,
                const int32_t *rec_idx, int64_t n_rec, float *rec_out,
                int64_t *err, int n_threads) {
    int64_t failed = 0;
#pragma omp parallel for schedule(static) num_threads(n_threads) reduction(+ : failed)
    for (int64_t b = 0; b < n_brains; ++b) {
        err[b] = run_brain(n_steps, k0, dt, state + b * NVAR * NC, iapp + b * 3 * NC,
                           smc_last + b, smc_on + smc_ptr[b], smc_ptr[b + 1] - smc_ptr[b],
                           dbs_last + b, dbs_on + dbs_ptr[b], dbs_ptr[b + 1] - dbs_ptr[b],
                           smc_amp, smc_width, dbs_amp, dbs_width,
                           gpi_acc + b * NC, gpi_out + b * n_blocks * NC, block_steps,
                           spk_step + b * spk_cap, spk_cell + b * spk_cap, spk_count + b, spk_cap,
                           rec_idx, n_rec, n_rec ? rec_out + b * n_steps * n_rec : rec_out);
        failed += (err[b] != ERR_OK);
    }
    return failed;
}
