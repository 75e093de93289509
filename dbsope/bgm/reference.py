"""Plain-numpy reference of the basal-ganglia network: the oracle the compiled kernel is tested against.

Literally the original update order (bgm.md §6), one Python iteration per Euler step, vectorised over brains and
cells only. It is ~100× slower than the kernel and exists to test it, never to run experiments. Its call signature
is the kernel's (dbsope.bgm.kernel.run), so dbsope.bgm.batch drives either with the same arrays.
"""

from __future__ import annotations

import numpy as np

from dbsope.bgm.kernel import ERR_OK, ERR_SPIKE_OVERFLOW
from dbsope.bgm.params import N_CELLS, VAR_INDEX

ALPHA_TAU_MS = 5.0
SPIKE_THRESHOLDS_MV = np.array([-40.0, -10.0, -10.0, -10.0])


def sig(x: np.ndarray) -> np.ndarray:
    """σ(x) = 1/(1+e^(−x)) (bgm.md, notation)."""
    return 1.0 / (1.0 + np.exp(-x))


def _ring(s: np.ndarray, offset: int) -> np.ndarray:
    """Partner j+offset of every cell j (indices wrap mod n, bgm.md §3)."""
    return np.roll(s, -offset, axis=-1)


def _gp_rates(V, n, h, r, ca, iapp, isyn, dt):  # type: ignore[no-untyped-def]
    """One Euler step of the GPe/GPi intrinsic currents and gates (bgm.md §1.3, §1.4)."""
    minf, ainf, sinf = sig((V + 37) / 10), sig((V + 57) / 2), sig((V + 35) / 2)
    ninf, hinf = sig((V + 50) / 14), sig(-(V + 58) / 12)
    tau, rinf = 0.05 + 0.27 * sig(-(V + 40) / 12), sig(-(V + 70) / 2)
    IL = 0.1 * (V + 65)
    IK = 30 * n**4 * (V + 80)
    INa = 120 * minf**3 * h * (V - 55)
    IT = 0.5 * ainf**3 * r * (V - 120)
    ICa = 0.15 * sinf**2 * (V - 120)
    IAHP = 10 * (V + 80) * ca / (ca + 10)
    return (
        V + dt * (-IL - IK - INa - IT - ICa - IAHP - isyn + iapp),
        n + dt * 0.1 * (ninf - n) / tau,
        h + dt * 0.05 * (hinf - h) / tau,
        r + dt * (rinf - r) / 30.0,
        ca + dt * 1e-4 * (-ICa - IT - 15 * ca),
    )


def _pulse(i: int, onsets: np.ndarray, last: np.ndarray, width: int, amp: float) -> np.ndarray:
    """Input at index i for every brain; ``onsets`` is a list of per-brain sorted absolute onset indices."""
    out = np.zeros(len(onsets))
    for b, on in enumerate(onsets):
        started = on[on <= i]
        if started.size:
            last[b] = max(last[b], started[-1])
        out[b] = amp if last[b] <= i < last[b] + width else 0.0
    return out


def run(
    *,
    n_steps: int,
    k0: int,
    dt: float,
    state: np.ndarray,
    iapp: np.ndarray,
    smc_last: np.ndarray,
    smc_on: np.ndarray,
    smc_ptr: np.ndarray,
    dbs_last: np.ndarray,
    dbs_on: np.ndarray,
    dbs_ptr: np.ndarray,
    smc_amp: float,
    smc_width: int,
    dbs_amp: float,
    dbs_width: int,
    gpi_acc: np.ndarray,
    gpi_out: np.ndarray,
    block_steps: int,
    spk_step: np.ndarray,
    spk_cell: np.ndarray,
    spk_count: np.ndarray,
    rec_idx: np.ndarray,
    rec_out: np.ndarray,
    err: np.ndarray,
    n_threads: int | None = None,
) -> None:
    """Advance every brain in place, exactly as kernel.c's bgm_run (same arguments, same outputs)."""
    B = state.shape[0]
    x = {name: state[:, i, :] for name, i in VAR_INDEX.items()}  # views: updates write into ``state``
    i_stn, i_gpe, i_gpi = iapp[:, 0, :], iapp[:, 1, :], iapp[:, 2, :]
    smc = [smc_on[smc_ptr[b] : smc_ptr[b + 1]] for b in range(B)]
    dbs = [dbs_on[dbs_ptr[b] : dbs_ptr[b + 1]] for b in range(B)]
    u_stn = 0.43 * np.e / ALPHA_TAU_MS / dt
    u_gpi = 0.3 * np.e / ALPHA_TAU_MS / dt
    err[:] = ERR_OK
    alive = np.ones(B, dtype=bool)
    block = 0
    spk_cap = spk_step.shape[1]

    for k in range(n_steps):
        inew = k0 + k + 1
        # 1. everything from the old state, synaptic s included
        V_old = [x["th_v"].copy(), x["stn_v"].copy(), x["gpe_v"].copy(), x["gpi_v"].copy()]
        s_stn, s_gpe, s_gpi = x["stn_s"].copy(), x["gpe_s"].copy(), x["gpi_s"].copy()
        gpe_to_stn = 0.5 * (s_gpe + _ring(s_gpe, 1))
        stn_to_gp = 0.15 * (s_stn + _ring(s_stn, -1))
        gpe_to_gp = 0.5 * (_ring(s_gpe, 1) + _ring(s_gpe, -2))
        # 2. inputs at the new index
        ismc = _pulse(inew, smc, smc_last, smc_width, smc_amp)[:, None]
        idbs = _pulse(inew, dbs, dbs_last, dbs_width, dbs_amp)[:, None]

        # 3. TH (bgm.md §1.1)
        V, h, r = x["th_v"], x["th_h"], x["th_r"]
        minf, pinf = sig((V + 37) / 7), sig((V + 60) / 6.2)
        hinf, rinf = sig(-(V + 41) / 4), sig(-(V + 84) / 4)
        ah, bh = 0.128 * np.exp(-(V + 46) / 18), 4 * sig((V + 23) / 5)
        tauh, taur = 1 / (ah + bh), 0.15 * (28 + np.exp(-(V + 25) / 10.5))
        I = (
            0.05 * (V + 70)
            + 3 * minf**3 * h * (V - 50)
            + 5 * (0.75 * (1 - h)) ** 4 * (V + 75)
            + 5 * pinf**2 * r * V
            + 0.112 * (V + 85) * s_gpi
        )
        th_new = (V + dt * (-I + ismc), h + dt * (hinf - h) / tauh, r + dt * (rinf - r) / taur)

        # STN (bgm.md §1.2)
        V, n, h, r, c, ca = (x[f"stn_{v}"] for v in ("v", "n", "h", "r", "c", "ca"))
        minf, ainf = sig((V + 30) / 15), sig((V + 63) / 7.8)
        binf = sig((r - 0.4) / 0.1) - sig(np.float64(-4.0))
        ninf, hinf = sig((V + 32) / 8), sig(-(V + 39) / 3.1)
        rinf, cinf = sig(-(V + 67) / 2), sig((V + 20) / 8)
        taun, tauc = 1 + 100 * sig(-(V + 80) / 26), 1 + 10 * sig(-(V + 80) / 26)
        tauh, taur = 1 + 500 * sig(-(V + 57) / 3), 7.1 + 17.5 * sig(-(V - 68) / 2.2)
        IT = 0.5 * ainf**3 * binf**2 * (V - 140)
        ICa = 2 * c**2 * (V - 140)
        I = (
            2.25 * (V + 60)
            + 45 * n**4 * (V + 80)
            + 37 * minf**3 * h * (V - 55)
            + IT
            + ICa
            + 20 * (V + 80) * ca / (ca + 15)
            + gpe_to_stn * (V + 85)
        )
        stn_new = (
            V + dt * (-I + i_stn + idbs),
            n + dt * 0.75 * (ninf - n) / taun,
            h + dt * 0.75 * (hinf - h) / tauh,
            r + dt * 0.2 * (rinf - r) / taur,
            c + dt * 0.08 * (cinf - c) / tauc,
            ca + dt * 3.75e-5 * (-ICa - IT - 22.5 * ca),
        )

        # GPe (bgm.md §1.3); its s uses the old V
        V = x["gpe_v"]
        gpe_new = _gp_rates(
            V, x["gpe_n"], x["gpe_h"], x["gpe_r"], x["gpe_ca"], i_gpe, stn_to_gp * V + gpe_to_gp * (V + 85), dt
        )
        gpe_s_new = s_gpe + dt * (2 * (1 - s_gpe) * sig((V - 20 + 57) / 2) - 0.04 * s_gpe)
        # GPi (bgm.md §1.4)
        V = x["gpi_v"]
        gpi_new = _gp_rates(
            V, x["gpi_n"], x["gpi_h"], x["gpi_r"], x["gpi_ca"], i_gpi, stn_to_gp * V + gpe_to_gp * (V + 85), dt
        )

        for names, values in (
            (("th_v", "th_h", "th_r"), th_new),
            (("stn_v", "stn_n", "stn_h", "stn_r", "stn_c", "stn_ca"), stn_new),
            (("gpe_v", "gpe_n", "gpe_h", "gpe_r", "gpe_ca"), gpe_new),
            (("gpi_v", "gpi_n", "gpi_h", "gpi_r", "gpi_ca"), gpi_new),
        ):
            for name, value in zip(names, values):
                x[name][alive] = value[alive]
        x["gpe_s"][alive] = gpe_s_new[alive]

        # 4. alpha synapses (bgm.md §2): crossing of −10 mV between the old and the new V
        for pre, u in (("stn", u_stn), ("gpi", u_gpi)):
            fired = (V_old[1 if pre == "stn" else 3] < -10) & (x[f"{pre}_v"] > -10)
            s_new = x[f"{pre}_s"] + dt * x[f"{pre}_z"]
            z_new = x[f"{pre}_z"] + dt * (
                np.where(fired, u, 0.0) - 2 * x[f"{pre}_z"] / ALPHA_TAU_MS - s_new / ALPHA_TAU_MS**2
            )
            x[f"{pre}_s"][alive], x[f"{pre}_z"][alive] = s_new[alive], z_new[alive]

        # recording
        V_new = [x["th_v"], x["stn_v"], x["gpe_v"], x["gpi_v"]]
        for u in range(4):
            crossed = (V_old[u] < SPIKE_THRESHOLDS_MV[u]) & (V_new[u] > SPIKE_THRESHOLDS_MV[u])
            for b, j in zip(*np.nonzero(crossed & alive[:, None])):
                if spk_count[b] >= spk_cap:
                    err[b], alive[b] = ERR_SPIKE_OVERFLOW, False
                    continue
                spk_step[b, spk_count[b]] = k + 1
                spk_cell[b, spk_count[b]] = u * N_CELLS + j
                spk_count[b] += 1
        gpi_acc[alive] += x["gpi_v"][alive]
        if inew % block_steps == 0:
            gpi_out[alive, block] = (gpi_acc[alive] / block_steps).astype(np.float32)
            gpi_acc[alive] = 0.0
            block += 1
            bad = alive & ~np.isfinite(state).all(axis=(1, 2))
            err[bad], alive[bad] = inew, False
        if rec_idx.size:
            flat = np.concatenate(V_new, axis=1)
            rec_out[alive, k] = flat[alive][:, rec_idx].astype(np.float32)
        if not alive.any():
            return
    bad = alive & ~np.isfinite(state).all(axis=(1, 2))
    err[bad] = k0 + n_steps
