/* Compiled hot loop of the So, Kent & Grill (2012) basal-ganglia network with DBS (spec: docs/bgm.md).
 *
 * One call advances B independent brains by n_steps forward-Euler steps of dt ms. Brains are SIMD lanes: a
 * group of G brains (4, 2 or 1; 8 in float32) lays its 10 cells per nucleus out as 10·G contiguous lanes, brain
 * fastest, so gcc calls glibc's vector exp (libmvec) on full vectors (4 brains = 10 AVX2 vectors per nucleus, no
 * idle lane; one brain alone = 12 lanes, 2 idle). Groups run in parallel (OpenMP). Every lane's arithmetic is the
 * same sequence of IEEE operations whatever the group, the thread or the batch, so a brain's numbers never depend
 * on them; the float64 default gives bit for bit what the one-brain-per-iteration kernel before it gave
 * (tests/test_bgm_kernel_identity.py).
 *
 * Update order (bgm.md §6): every rate and current from the old state (synaptic s included); inputs at the new
 * index; V, gates and Ca advanced; GPe s from the old V; STN/GPi alpha synapses after the crossing test.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#ifdef _OPENMP
#include <omp.h>
#endif

#pragma omp declare simd notinbranch
extern double exp(double);
#pragma omp declare simd notinbranch
extern float expf(float);

/* DBSOPE_FLOAT32 (opt-in, kernel.py's precision="float32", built with -fsingle-precision-constant): float state
 * and arithmetic, libmvec's expf, groups of up to 8 brains. Default: the float64 kernel every stored artifact
 * was made with. VL: lanes per vector the groups are padded to. */
#ifdef DBSOPE_FLOAT32
typedef float real;
#define EXP expf
#define GMAX 8
#ifndef DBSOPE_VL
#define DBSOPE_VL 8
#endif
#else
typedef double real;
#define EXP exp
#define GMAX 4
#define DBSOPE_VL 4
#endif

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
#define ERR_NO_MEMORY (-3)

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
/* lanes of a group: G brains x 10 cells, padded to whole vectors; lane e = cell * G + brain */
#define NEMAX ((NC * GMAX + DBSOPE_VL - 1) / DBSOPE_VL * DBSOPE_VL)

/* x / c for a constant c: a true division in float64 (every stored artifact's bits); in float32 a product with
 * the reciprocal. (An exact division-free quotient, Markstein's fma correction, measured no faster in float64.) */
#ifdef DBSOPE_FLOAT32
#define DIVC(x, c) ((x) * (1.0 / (c)))
#else
#define DIVC(x, c) ((x) / (c))
#endif

#pragma omp declare simd
static inline void recip2(real a, real b, real *ia, real *ib) {
    const real t = 1.0 / (a * b);
    *ia = b * t;
    *ib = a * t;
}

/* One brain's pointers into the caller's per-brain arrays (bgm_run's arguments sliced at brain b). */
typedef struct {
    double *x; const double *iapp;
    int64_t *smc_last; const int64_t *smc_on; int64_t n_smc;
    int64_t *dbs_last; const int64_t *dbs_on; int64_t n_dbs;
    double *gpi_acc; float *gpi_out;
    int32_t *spk_step; int16_t *spk_cell; int64_t *spk_count;
    float *rec_out;
    int64_t *err;
} brain_io;

typedef struct {
    int64_t n_steps, k0; double dt;
    double smc_amp, dbs_amp; int64_t smc_width, dbs_width, block_steps, spk_cap;
    const int32_t *rec_idx; int64_t n_rec;
} run_args;

/* Advance G brains together, G = 1, 2 or 4: every vector lane is one cell of one brain, so 4 brains fill 10
 * AVX2 vectors per nucleus with no idle lane (G = 2: 5 vectors; G = 1: 10 cells padded to 12 lanes, the idle
 * lanes 10, 11 copying cells 0, 1 and evolving without synaptic input). Every lane's arithmetic is the same
 * sequence of operations whatever G, so a brain's numbers never depend on its group. */
static inline __attribute__((always_inline)) void run_group(const int G, const run_args *a, brain_io *io) {
    const int NE = (NC * G + DBSOPE_VL - 1) / DBSOPE_VL * DBSOPE_VL;
    const int64_t n_steps = a->n_steps, k0 = a->k0;
    const real dt = (real)a->dt;
    real x[NVAR][NEMAX] __attribute__((aligned(64)));
    real ia[3][NEMAX] __attribute__((aligned(64)));
    for (int v = 0; v < NVAR; ++v)
        for (int e = 0; e < NE; ++e) x[v][e] = io[e % G].x[v * NC + (e / G) % NC];
    for (int v = 0; v < 3; ++v)
        for (int e = 0; e < NE; ++e) ia[v][e] = io[e % G].iapp[v * NC + (e / G) % NC];
    real *thV = x[TH_V], *thH = x[TH_H], *thR = x[TH_R];
    real *snV = x[STN_V], *snN = x[STN_N], *snH = x[STN_H], *snR = x[STN_R];
    real *snC = x[STN_C], *snCa = x[STN_CA], *snS = x[STN_S], *snZ = x[STN_Z];
    real *geV = x[GPE_V], *geN = x[GPE_N], *geH = x[GPE_H], *geR = x[GPE_R], *geCa = x[GPE_CA], *geS = x[GPE_S];
    real *giV = x[GPI_V], *giN = x[GPI_N], *giH = x[GPI_H], *giR = x[GPI_R], *giCa = x[GPI_CA];
    real *giS = x[GPI_S], *giZ = x[GPI_Z];
    const real *iSTN = ia[0], *iGPE = ia[1], *iGPI = ia[2];

    const real sig_m4 = 1.0 / (1.0 + EXP(4.0));
    const real c_th_r = EXP(43.0 / 4.0), c_stn_c = EXP(12.0 / 8.0);
    const real c_gp_s = EXP(11.0), c_gp_syn = EXP(10.0), c_gp_r = EXP(6.5), c_gp_tau = EXP(-18.0 / 12.0);
    const real u_stn = 0.43 * E_NUMBER / ALPHA_TAU_MS / dt, u_gpi = 0.3 * E_NUMBER / ALPHA_TAU_MS / dt;
    const real a1 = 2.0 / ALPHA_TAU_MS, a2 = 1.0 / (ALPHA_TAU_MS * ALPHA_TAU_MS);
    int64_t smc_ptr[GMAX] = {0}, dbs_ptr[GMAX] = {0}, n_spk[GMAX], block = 0;
    int alive[GMAX];
    for (int g = 0; g < G; ++g) { n_spk[g] = *io[g].spk_count; alive[g] = 1; }
    real old[4][NEMAX] __attribute__((aligned(64)));
    real gpe2stn[NEMAX] __attribute__((aligned(64))) = {0}, stn2gp[NEMAX] __attribute__((aligned(64))) = {0};
    real gpe2gp[NEMAX] __attribute__((aligned(64))) = {0}, gpiS_old[NEMAX] __attribute__((aligned(64))) = {0};
    real ismc[NEMAX] __attribute__((aligned(64))), idbs[NEMAX] __attribute__((aligned(64)));
    double acc[NEMAX] __attribute__((aligned(64)));
    real ex[23][NEMAX] __attribute__((aligned(64)));
    for (int e = 0; e < NC * G; ++e) acc[e] = io[e % G].gpi_acc[e / G];

    for (int64_t k = 0; k < n_steps; ++k) {
        const int64_t inew = k0 + k + 1;
        for (int j = 0; j < NC; ++j) {
            const int jn = (j + 1) % NC, jp = (j + NC - 1) % NC, jp2 = (j + NC - 2) % NC;
            for (int g = 0; g < G; ++g) {
                const int e = j * G + g;
                gpe2stn[e] = 0.5 * (geS[e] + geS[jn * G + g]);
                stn2gp[e] = 0.15 * (snS[e] + snS[jp * G + g]);
                gpe2gp[e] = 0.5 * (geS[jn * G + g] + geS[jp2 * G + g]);
                gpiS_old[e] = giS[e];
            }
        }
        for (int e = 0; e < NE; ++e) { old[0][e] = thV[e]; old[1][e] = snV[e]; old[2][e] = geV[e]; old[3][e] = giV[e]; }
        real ps[GMAX], pd[GMAX];
        for (int g = 0; g < G; ++g) {
            if (!alive[g]) { ps[g] = pd[g] = 0.0; continue; }
            ps[g] = pulse_at(inew, io[g].smc_on, io[g].n_smc, &smc_ptr[g], io[g].smc_last, a->smc_width, a->smc_amp);
            pd[g] = pulse_at(inew, io[g].dbs_on, io[g].n_dbs, &dbs_ptr[g], io[g].dbs_last, a->dbs_width, a->dbs_amp);
        }
        for (int e = 0; e < NE; ++e) { ismc[e] = ps[e % G]; idbs[e] = pd[e % G]; }

        /* Every exp of the step depends only on the old state: one call-only loop, so the arithmetic loops below
         * have no calls and no spills around them (measured ≈ 3 % faster than exps inside each nucleus loop). */
#pragma omp simd aligned(thV, snV, snR, geV, giV : 32)
        for (int j = 0; j < NE; ++j) {
            const real Vt = thV[j], Vs = snV[j], rs = snR[j], Ve = geV[j], Vi = giV[j];
            ex[0][j] = EXP(DIVC(-(Vt + 37.0), 7.0)); ex[1][j] = EXP(DIVC(-(Vt + 60.0), 6.2));
            ex[2][j] = EXP((Vt + 41.0) / 4.0); ex[3][j] = EXP(DIVC(-(Vt + 23.0), 5.0));
            ex[4][j] = EXP(DIVC(-(Vt + 46.0), 18.0)); ex[5][j] = EXP(DIVC(-(Vt + 25.0), 10.5));
            ex[6][j] = EXP(DIVC(-(Vs + 30.0), 15.0)); ex[7][j] = EXP(-(Vs + 63.0) / 7.8);
            ex[8][j] = EXP(DIVC(-(rs - 0.4), 0.1)); ex[9][j] = EXP(-(Vs + 32.0) / 8.0);
            ex[10][j] = EXP(DIVC(Vs + 39.0, 3.1)); ex[11][j] = EXP((Vs + 67.0) / 2.0);
            ex[12][j] = EXP(DIVC(Vs + 57.0, 3.0)); ex[13][j] = EXP(DIVC(Vs - 68.0, 2.2));
            ex[14][j] = EXP(DIVC(Vs + 80.0, 26.0));
            ex[15][j] = EXP(DIVC(-(Ve + 37.0), 10.0)); ex[16][j] = EXP(-(Ve + 57.0) / 2.0);
            ex[17][j] = EXP(DIVC(-(Ve + 50.0), 14.0)); ex[18][j] = EXP(DIVC(Ve + 58.0, 12.0));
            ex[19][j] = EXP(DIVC(-(Vi + 37.0), 10.0)); ex[20][j] = EXP(-(Vi + 57.0) / 2.0);
            ex[21][j] = EXP(DIVC(-(Vi + 50.0), 14.0)); ex[22][j] = EXP(DIVC(Vi + 58.0, 12.0));
        }
#pragma omp simd aligned(thV, thH, thR, gpiS_old, ismc : 32)
        for (int j = 0; j < NE; ++j) { /* TH, bgm.md §1.1 */
            const real V = thV[j], h = thH[j], r = thR[j];
            const real Em = ex[0][j], Ep = ex[1][j], Eh = ex[2][j], Eb = ex[3][j];
            const real ah = 0.128 * ex[4][j], taur = 0.15 * (28.0 + ex[5][j]);
            real minf, pinf, hinf, rinf, sb, itaur;
            recip2(1.0 + Em, 1.0 + Ep, &minf, &pinf);
            recip2(1.0 + Eh, 1.0 + Eh * c_th_r, &hinf, &rinf);
            recip2(1.0 + Eb, taur, &sb, &itaur);
            const real bh = 4.0 * sb;
            const real kk = 0.75 * (1.0 - h), k2 = kk * kk;
            const real IL = 0.05 * (V + 70.0), INa = 3.0 * minf * minf * minf * h * (V - 50.0);
            const real IK = 5.0 * k2 * k2 * (V + 75.0), IT = 5.0 * pinf * pinf * r * V;
            const real Isyn = 0.112 * (V + 85.0) * gpiS_old[j];
            thV[j] = V + dt * (-IL - INa - IK - IT - Isyn + ismc[j]);
            thH[j] = h + dt * (hinf - h) * (ah + bh);
            thR[j] = r + dt * (rinf - r) * itaur;
        }
#pragma omp simd aligned(snV, snN, snH, snR, snC, snCa, gpe2stn, iSTN, idbs : 32)
        for (int j = 0; j < NE; ++j) { /* STN, bgm.md §1.2 */
            const real V = snV[j], n = snN[j], h = snH[j], r = snR[j], c = snC[j], ca = snCa[j];
            const real Em = ex[6][j], Ea = ex[7][j], Eb = ex[8][j], En = ex[9][j], Eh = ex[10][j], Er = ex[11][j];
            const real Eth = ex[12][j], Etr = ex[13][j], E80 = ex[14][j];
            real minf, ainf, sb, ninf, cinf, hinf, rinf, itaun, itauc, itauh, itaur, ica;
            recip2(1.0 + Em, 1.0 + Ea, &minf, &ainf);
            recip2(1.0 + Eb, 1.0 + En, &sb, &ninf);
            recip2(1.0 + En * c_stn_c, 1.0 + Eh, &cinf, &hinf);
            recip2(1.0 + Er, 101.0 + E80, &rinf, &itaun);
            recip2(11.0 + E80, 501.0 + Eth, &itauc, &itauh);
            recip2(24.6 + 7.1 * Etr, ca + 15.0, &itaur, &ica);
            itaun *= 1.0 + E80; itauc *= 1.0 + E80; itauh *= 1.0 + Eth; itaur *= 1.0 + Etr;
            const real binf = sb - sig_m4, n2 = n * n;
            const real IL = 2.25 * (V + 60.0), IK = 45.0 * n2 * n2 * (V + 80.0);
            const real INa = 37.0 * minf * minf * minf * h * (V - 55.0);
            const real IT = 0.5 * ainf * ainf * ainf * binf * binf * (V - 140.0);
            const real ICa = 2.0 * c * c * (V - 140.0), IAHP = 20.0 * (V + 80.0) * ca * ica;
            const real Isyn = (V + 85.0) * gpe2stn[j];
            snV[j] = V + dt * (-IL - IK - INa - IT - ICa - IAHP - Isyn + iSTN[j] + idbs[j]);
            snN[j] = n + dt * 0.75 * (ninf - n) * itaun;
            snH[j] = h + dt * 0.75 * (hinf - h) * itauh;
            snR[j] = r + dt * 0.2 * (rinf - r) * itaur;
            snC[j] = c + dt * 0.08 * (cinf - c) * itauc;
            snCa[j] = ca + dt * 3.75e-5 * (-ICa - IT - 22.5 * ca);
        }
#define GP_STEP(Vp, Np, Hp, Rp, CAp, Ip, E0, SYNp)                                                                 \
    {                                                                                                            \
        const real V = Vp[j], n = Np[j], h = Hp[j], r = Rp[j], ca = CAp[j];                                    \
        const real Em = ex[E0][j], Ea = ex[E0 + 1][j], En = ex[E0 + 2][j], Eh = ex[E0 + 3][j];                 \
        const real Et = Eh * c_gp_tau;                                                                         \
        real minf, ainf, sinf, rinf, ninf, hinf, itau, ica;                                                    \
        recip2(1.0 + Em, 1.0 + Ea, &minf, &ainf);                                                                \
        recip2(1.0 + Ea * c_gp_s, Ea + c_gp_r, &sinf, &rinf);                                                    \
        recip2(1.0 + En, 1.0 + Eh, &ninf, &hinf);                                                                \
        recip2(0.32 + 0.05 * Et, ca + 10.0, &itau, &ica);                                                        \
        rinf *= Ea; itau *= 1.0 + Et;                                                                            \
        const real n2 = n * n;                                                                                 \
        const real IL = 0.1 * (V + 65.0), IK = 30.0 * n2 * n2 * (V + 80.0);                                    \
        const real INa = 120.0 * minf * minf * minf * h * (V - 55.0);                                         \
        const real IT = 0.5 * ainf * ainf * ainf * r * (V - 120.0), ICa = 0.15 * sinf * sinf * (V - 120.0);  \
        const real IAHP = 10.0 * (V + 80.0) * ca * ica;                                                        \
        const real Isyn = V * stn2gp[j] + (V + 85.0) * gpe2gp[j];                                              \
        Vp[j] = V + dt * (-IL - IK - INa - IT - ICa - IAHP - Isyn + Ip[j]);                                      \
        Np[j] = n + dt * 0.1 * (ninf - n) * itau;                                                                \
        Hp[j] = h + dt * 0.05 * (hinf - h) * itau;                                                               \
        Rp[j] = r + DIVC(dt * (rinf - r), 30.0);                                                                 \
        CAp[j] = ca + dt * 1e-4 * (-ICa - IT - 15.0 * ca);                                                       \
        SYNp                                                                                                     \
    }
#pragma omp simd aligned(geV, geN, geH, geR, geCa, geS, stn2gp, gpe2gp, iGPE : 32)
        for (int j = 0; j < NE; ++j) /* GPe, bgm.md §1.3; s from the old V: σ((V−20+57)/2) = 1/(1 + e^10·Ea) */
            GP_STEP(geV, geN, geH, geR, geCa, iGPE, 15,
                    geS[j] += dt * (2.0 * (1.0 - geS[j]) / (1.0 + c_gp_syn * Ea) - 0.04 * geS[j]);)
#pragma omp simd aligned(giV, giN, giH, giR, giCa, stn2gp, gpe2gp, iGPI : 32)
        for (int j = 0; j < NE; ++j) /* GPi, bgm.md §1.4: GPe intrinsics, the same synaptic drive formula */
            GP_STEP(giV, giN, giH, giR, giCa, iGPI, 19, ;)
#undef GP_STEP
        for (int j = 0; j < NC * G; ++j) { /* alpha synapses, bgm.md §2 */
            const real us = (old[1][j] < -10.0 && snV[j] > -10.0) ? u_stn : 0.0;
            const real ss = snS[j] + dt * snZ[j];
            snZ[j] += dt * (us - a1 * snZ[j] - a2 * ss);
            snS[j] = ss;
            const real ug = (old[3][j] < -10.0 && giV[j] > -10.0) ? u_gpi : 0.0;
            const real sg = giS[j] + dt * giZ[j];
            giZ[j] += dt * (ug - a1 * giZ[j] - a2 * sg);
            giS[j] = sg;
        }

        /* recording: spikes of all 40 cells, GPi 1-kHz block means, optional full-rate voltages */
        const real *vnew[4] = {thV, snV, geV, giV};
        int any = 0; /* spikes are rare: one vector test per step instead of 160 scalar ones (measured 11 %) */
#pragma omp simd reduction(| : any)
        for (int e = 0; e < NC * G; ++e)
            any |= ((old[0][e] < -40.0) & (thV[e] > -40.0)) | ((old[1][e] < -10.0) & (snV[e] > -10.0))
                 | ((old[2][e] < -10.0) & (geV[e] > -10.0)) | ((old[3][e] < -10.0) & (giV[e] > -10.0));
        for (int u = 0; any && u < 4; ++u) {
            const real thr = (u == 0) ? -40.0 : -10.0;
            for (int e = 0; e < NC * G; ++e) {
                if (old[u][e] < thr && vnew[u][e] > thr) {
                    const int g = e % G;
                    if (!alive[g]) continue;
                    if (n_spk[g] >= a->spk_cap) { *io[g].err = ERR_SPIKE_OVERFLOW; alive[g] = 0; continue; }
                    io[g].spk_step[n_spk[g]] = (int32_t)(k + 1);
                    io[g].spk_cell[n_spk[g]] = (int16_t)(u * NC + e / G);
                    ++n_spk[g];
                }
            }
        }
        for (int e = 0; e < NC * G; ++e) acc[e] += giV[e];
        for (int64_t q = 0; q < a->n_rec; ++q) {
            const int32_t c = a->rec_idx[q];
            for (int g = 0; g < G; ++g)
                if (alive[g]) io[g].rec_out[k * a->n_rec + q] = (float)vnew[c / NC][(c % NC) * G + g];
        }
        if (inew % a->block_steps == 0) {
            for (int e = 0; e < NC * G; ++e) {
                const int g = e % G;
                if (alive[g]) io[g].gpi_out[block * NC + e / G] = (float)(acc[e] / (double)a->block_steps);
                acc[e] = 0.0;
            }
            ++block;
            int finite[GMAX];
            for (int g = 0; g < G; ++g) finite[g] = 1;
            for (int v = 0; v < NVAR; ++v)
                for (int e = 0; e < NC * G; ++e) finite[e % G] &= isfinite(x[v][e]);
            int n_alive = 0;
            for (int g = 0; g < G; ++g) {
                if (alive[g] && !finite[g]) {
                    for (int j = 0; j < NC; ++j) io[g].gpi_acc[j] = 0.0;
                    *io[g].spk_count = n_spk[g];
                    *io[g].err = inew;
                    alive[g] = 0;
                }
                n_alive += alive[g];
            }
            if (!n_alive) return;
        }
    }
    for (int g = 0; g < G; ++g) {
        if (!alive[g]) continue;
        for (int v = 0; v < NVAR; ++v)
            for (int j = 0; j < NC; ++j) io[g].x[v * NC + j] = x[v][j * G + g];
        for (int j = 0; j < NC; ++j) io[g].gpi_acc[j] = acc[j * G + g];
        *io[g].spk_count = n_spk[g];
        int finite = 1;
        for (int v = 0; v < NVAR * NC; ++v) finite &= isfinite(io[g].x[v]);
        *io[g].err = finite ? ERR_OK : k0 + n_steps;
    }
}

static void run_group1(const run_args *a, brain_io *io) { run_group(1, a, io); }
static void run_group2(const run_args *a, brain_io *io) { run_group(2, a, io); }
static void run_group4(const run_args *a, brain_io *io) { run_group(4, a, io); }
#if GMAX >= 8
static void run_group8(const run_args *a, brain_io *io) { run_group(8, a, io); }
#endif

/* Advance B brains; returns the number of brains that failed. err[b] = -1 (ok), -2 (spike buffer overflow), -3 (no
 * memory for the group plan, nothing advanced) or the
 * absolute step index at which brain b's state was first seen non-finite. All per-brain arrays are C-contiguous.
 * Brains go in groups of 4 (2, 1 for the rest, or smaller groups when there are fewer brains than 4 per thread),
 * one group per OpenMP task; a brain's arithmetic never depends on its group, the thread or the batch. */
int64_t bgm_run(int64_t n_brains, int64_t n_steps, int64_t k0, double dt,
                double *state, const double *iapp,
                int64_t *smc_last, const int64_t *smc_on, const int64_t *smc_ptr,
                int64_t *dbs_last, const int64_t *dbs_on, const int64_t *dbs_ptr,
                double smc_amp, int64_t smc_width, double dbs_amp, int64_t dbs_width,
                double *gpi_acc, float *gpi_out, int64_t n_blocks, int64_t block_steps,
                int32_t *spk_step, int16_t *spk_cell, int64_t *spk_count, int64_t spk_cap,
                const int32_t *rec_idx, int64_t n_rec, float *rec_out,
                int64_t *err, int n_threads) {
    const run_args a = {n_steps, k0, dt, smc_amp, dbs_amp, smc_width, dbs_width, block_steps, spk_cap, rec_idx, n_rec};
    brain_io *io = malloc((size_t)(n_brains > 0 ? n_brains : 1) * sizeof *io);
    int64_t *start = malloc((size_t)(n_brains + 1) * sizeof *start);
    if (!io || !start) {
        free(io);
        free(start);
        for (int64_t b = 0; b < n_brains; ++b) err[b] = ERR_NO_MEMORY;
        return n_brains;
    }
    for (int64_t b = 0; b < n_brains; ++b) {
        io[b] = (brain_io){state + b * NVAR * NC, iapp + b * 3 * NC,
                           smc_last + b, smc_on + smc_ptr[b], smc_ptr[b + 1] - smc_ptr[b],
                           dbs_last + b, dbs_on + dbs_ptr[b], dbs_ptr[b + 1] - dbs_ptr[b],
                           gpi_acc + b * NC, gpi_out + b * n_blocks * NC,
                           spk_step + b * spk_cap, spk_cell + b * spk_cap, spk_count + b,
                           n_rec ? rec_out + b * n_steps * n_rec : rec_out, err + b};
        err[b] = ERR_OK;
    }
    int64_t g_max = GMAX;
    while (g_max > 1 && n_brains < g_max * (int64_t)n_threads) g_max /= 2;
    int64_t n_groups = 0;
    for (int64_t b = 0; b < n_brains; ++n_groups) {
        start[n_groups] = b;
        int64_t size = g_max;
        while (size > n_brains - b) size /= 2;
        b += size;
    }
    start[n_groups] = n_brains;
#pragma omp parallel for schedule(dynamic, 1) num_threads(n_threads)
    for (int64_t q = 0; q < n_groups; ++q) {
        const int64_t size = start[q + 1] - start[q];
#if GMAX >= 8
        if (size == 8) run_group8(&a, io + start[q]);
        else
#endif
        if (size == 4) run_group4(&a, io + start[q]);
        else if (size == 2) run_group2(&a, io + start[q]);
        else run_group1(&a, io + start[q]);
    }
    int64_t failed = 0;
    for (int64_t b = 0; b < n_brains; ++b) failed += (err[b] != ERR_OK);
    free(io);
    free(start);
    return failed;
}
