"""Quality-of-control biomarkers of the BGM: the error index (EI) and GPi beta power (paper §2.2, Appendix B).

Whole-run forms (bgm.md §7), used by the simulator's CLI and fidelity tests:

- ``error_index``: the original ``calculateEI`` of So, Kent & Grill (2012), including its edge rule for the last
  scored pulse (bgm.md §7.1, §8).
- ``beta_power``: paper eq. (31) with the estimator of mdp.md §2 (mean removed, Hann-window periodogram, one-sided
  density, trapezoid over 13-35 Hz, per GPi cell, then the mean over cells); unit mV².

Windowed forms (mdp.md §2), the MDP state: ``running_error_index`` (e(t), one brain) and ``running_beta_power``
(β(t), vectorised over brains), both over the trailing 1000 ms and sampled at given times.
"""

from __future__ import annotations

import functools

import numpy as np

N_TH_CELLS = 10
EI_SCORE_FROM_MS = 200.0
"""The original ignores SMC pulses with onset before 200 ms (bgm.md §7.1)."""
RESPONSE_MS = 25.0
"""A TH cell should fire exactly once within 25 ms of an SMC pulse onset (paper Appendix B)."""
BETA_BAND_HZ: tuple[float, float] = (13.0, 35.0)
GPI_FS_HZ = 1000.0
"""GPi voltage is recorded at 1 kHz as means of 1-ms blocks (mdp.md §2)."""
TRAILING_MS = 1000.0
"""Both windowed biomarkers are statistics of the trailing 1000 ms (mdp.md §2)."""


def _cell_sorted(spike_times_ms: np.ndarray, spike_cells: np.ndarray, n_cells: int) -> tuple[np.ndarray, np.ndarray]:
    """Spike times grouped by cell and sorted within each cell, plus each cell's start offset (length n_cells+1)."""
    times = np.asarray(spike_times_ms, dtype=np.float64).ravel()
    cells = np.asarray(spike_cells).ravel()
    if times.shape != cells.shape:
        raise ValueError(f"spike_times_ms {times.shape} and spike_cells {cells.shape} must have the same length")
    if cells.size and (cells.min() < 0 or cells.max() >= n_cells or not np.all(cells == np.round(cells))):
        raise ValueError(
            f"spike_cells must be integers in [0, {n_cells}), got values in [{cells.min()}, {cells.max()}]"
        )
    cells = cells.astype(np.int64)
    order = np.lexsort((times, cells))
    offsets = np.searchsorted(cells[order], np.arange(n_cells + 1), side="left")
    return times[order], offsets


def _count_in(times: np.ndarray, offsets: np.ndarray, lo_ms: np.ndarray, hi_ms: np.ndarray) -> np.ndarray:
    """Spikes of each cell in [lo, hi): array (n_cells, n_intervals) for interval bounds of shape (n_intervals,)."""
    n_cells = len(offsets) - 1
    out = np.empty((n_cells, len(lo_ms)), dtype=np.int64)
    for c in range(n_cells):
        ct = times[offsets[c] : offsets[c + 1]]
        out[c] = np.searchsorted(ct, hi_ms, side="left") - np.searchsorted(ct, lo_ms, side="left")
    return np.maximum(out, 0)


def _check_onsets(smc_onsets_ms: np.ndarray) -> np.ndarray:
    onsets = np.asarray(smc_onsets_ms, dtype=np.float64).ravel()
    if onsets.size > 1 and np.any(np.diff(onsets) <= 0):
        raise ValueError("smc_onsets_ms must be strictly increasing")
    return onsets


def error_index(
    spike_times_ms: np.ndarray,
    spike_cells: np.ndarray,
    smc_onsets_ms: np.ndarray,
    t_end_ms: float,
    *,
    n_cells: int = N_TH_CELLS,
    score_from_ms: float = EI_SCORE_FROM_MS,
    response_ms: float = RESPONSE_MS,
) -> float:
    """Whole-run error index of one brain, exactly as the original ``calculateEI`` (bgm.md §7.1).

    Args:
        spike_times_ms: TH spike times (ms; upward crossings of -40 mV, time = first sample above), any order.
        spike_cells: the TH cell index in ``[0, n_cells)`` of each spike.
        smc_onsets_ms: onsets of every SMC pulse of the run, strictly increasing (ms).
        t_end_ms: ``tmax``, the end of the run (ms).
        n_cells: number of TH cells (cells that never fire still count).
        score_from_ms: pulses with onset ``>= score_from_ms`` and ``<= t_end_ms - response_ms`` are scored.
        response_ms: length of the response window after each pulse (ms).

    Per scored pulse p and cell: A = spikes in [t_p, t_p + 25), B = spikes in [t_p + 25, t_{p+1}); errors
    += 1 if |A| = 0 or |A| >= 2, += |B|. For the last scored pulse b2: if it is the last pulse of the run,
    A = spikes in [t_p, tmax) and B is empty; otherwise A = spikes in [t_p, t_{p+1}) and B as usual (a quirk
    of the original, kept). EI = errors / (scored pulses × cells); not bounded by 1. Returns NaN when no pulse
    is scored (the original is undefined there).
    """
    if n_cells < 1:
        raise ValueError(f"n_cells must be >= 1, got {n_cells}")
    onsets = _check_onsets(smc_onsets_ms)
    scored = np.flatnonzero((onsets >= score_from_ms) & (onsets <= t_end_ms - response_ms))
    if scored.size == 0:
        return float("nan")
    b1, b2 = int(scored[0]), int(scored[-1])
    times, offsets = _cell_sorted(spike_times_ms, spike_cells, n_cells)
    p = np.arange(b1, b2 + 1)
    t_p = onsets[p]
    t_next = np.append(onsets[1:], np.inf)[p]
    a_hi = t_p + response_ms
    b_lo, b_hi = t_p + response_ms, t_next.copy()
    if b2 == len(onsets) - 1:
        a_hi[-1] = t_end_ms
        b_hi[-1] = b_lo[-1]  # B empty
    else:
        a_hi[-1] = t_next[-1]
    n_a = _count_in(times, offsets, t_p, a_hi)
    n_b = _count_in(times, offsets, b_lo, b_hi)
    errors = (n_a != 1).sum() + n_b.sum()
    return float(errors) / (len(p) * n_cells)


@functools.lru_cache(maxsize=32)
def _band_dft(n: int, fs_hz: float, band_hz: tuple[float, float]) -> tuple[np.ndarray, np.ndarray, float]:
    """Hann-windowed, mean-removing DFT basis for the bins inside the band: (freqs (K,), basis (n, 2K) with the
    cos then the sin columns, one-sided density scale (K,))."""
    lo, hi = band_hz
    freqs = np.fft.rfftfreq(n, d=1.0 / fs_hz)
    k = np.flatnonzero((freqs >= lo) & (freqs <= hi))
    if k.size < 2:
        raise ValueError(
            f"{n} samples at {fs_hz} Hz (resolution {fs_hz / n:.3g} Hz) leave fewer than 2 bins in {band_hz} Hz"
        )
    window = 0.5 - 0.5 * np.cos(2.0 * np.pi * np.arange(n) / n)  # periodic Hann, as scipy's get_window
    phase = 2.0 * np.pi * np.outer(np.arange(n), k) / n
    basis = np.concatenate([window[:, None] * np.cos(phase), window[:, None] * np.sin(phase)], axis=1)
    basis -= basis.mean(axis=0)  # x @ (basis - mean rows) = DFT of (x - mean x): the mean removal, for free
    one_sided = np.where((k == 0) | (2 * k == n), 1.0, 2.0)
    basis.setflags(write=False)
    return freqs[k], basis, one_sided / (fs_hz * np.sum(window**2))


def band_power(x: np.ndarray, fs_hz: float, band_hz: tuple[float, float] = BETA_BAND_HZ, axis: int = -1) -> np.ndarray:
    """∫_band PSD(f) df of each signal along ``axis`` (mdp.md §2): mean removed, Hann-window periodogram,
    one-sided density (scipy.signal.periodogram conventions: periodic Hann, density scaling), trapezoid over the
    frequency bins inside ``band_hz`` (edges inclusive). Unit: (unit of x)².

    Only the in-band bins are computed (a DFT against a cached basis), which is what makes the per-window state
    cheap next to the simulation.
    """
    lo, hi = band_hz
    if not 0 <= lo < hi:
        raise ValueError(f"band_hz must be (lo, hi) with 0 <= lo < hi, got {band_hz}")
    if fs_hz <= 0:
        raise ValueError(f"fs_hz must be > 0, got {fs_hz}")
    x = np.asarray(x, dtype=np.float64)  # mixed float32 x float64 would miss BLAS
    axis = axis % max(x.ndim, 1)
    n = x.shape[axis] if x.ndim else 0
    if n < 2:
        raise ValueError(f"band_power needs at least 2 samples along axis {axis}, got {n}")
    freqs, basis, scale = _band_dft(n, float(fs_hz), (float(lo), float(hi)))
    spec = np.tensordot(x, basis, axes=([axis], [0]))  # the signal axis replaced by 2K trailing coefficients
    K = freqs.size
    psd = (spec[..., :K] ** 2 + spec[..., K:] ** 2) * scale
    return np.trapezoid(psd, freqs, axis=-1)


def beta_power(gpi_v_mv: np.ndarray, *, fs_hz: float = GPI_FS_HZ, band_hz: tuple[float, float] = BETA_BAND_HZ):
    """GPi beta power P_β (paper eq. 31; bgm.md §7.2 with the estimator of mdp.md §2), in mV².

    ``gpi_v_mv`` has shape (..., n_samples, n_cells): GPi membrane potential (e.g. ``rec.gpi_v_1khz``, sliced to
    the interval of interest), sampled at ``fs_hz``. Band power is computed per cell, then averaged over cells;
    returns a float for a 2-d input, else an array of the leading shape.
    """
    v = np.asarray(gpi_v_mv)
    if v.ndim < 2:
        raise ValueError(f"gpi_v_mv must have shape (..., n_samples, n_cells), got {v.shape}")
    out = band_power(v, fs_hz, band_hz, axis=-2).mean(axis=-1)
    return float(out) if out.ndim == 0 else out


def running_error_index(
    spike_times_ms: np.ndarray,
    spike_cells: np.ndarray,
    smc_onsets_ms: np.ndarray,
    sample_times_ms: np.ndarray,
    *,
    n_cells: int = N_TH_CELLS,
    trailing_ms: float = TRAILING_MS,
    response_ms: float = RESPONSE_MS,
    initial: float = 0.0,
) -> np.ndarray:
    """Windowed EI e(t) of one brain at each of ``sample_times_ms`` (mdp.md §2; the running form of eq. 30).

    Scored at t: the SMC pulses with onset in [t - trailing_ms, t - response_ms]. Per scored pulse p and cell:
    +1 if the cell fired 0 or >= 2 times in [t_p, t_p + 25), + the spikes in [t_p + 25, min(t_{p+1}, t))
    (spurious firing). e(t) = errors / (scored pulses × cells). Only spikes before t and pulses known by t are
    used, so e(t) is causal. With no scored pulse, e(t) repeats the previous sample (``initial`` before the first).

    The caller passes every spike and pulse that may matter (at least those from ``min(sample_times) -
    trailing_ms`` on); ``sample_times_ms`` must be increasing.
    """
    t_s = np.asarray(sample_times_ms, dtype=np.float64).ravel()
    if t_s.size > 1 and np.any(np.diff(t_s) <= 0):
        raise ValueError("sample_times_ms must be strictly increasing")
    onsets = _check_onsets(smc_onsets_ms)
    times, offsets = _cell_sorted(spike_times_ms, spike_cells, n_cells)
    out = np.empty(t_s.shape, dtype=np.float64)
    if onsets.size == 0:
        out[:] = initial
        return out
    t_next = np.append(onsets[1:], np.inf)
    wrong_count = (_count_in(times, offsets, onsets, onsets + response_ms) != 1).sum(axis=0)
    b_lo = onsets + response_ms
    spurious_full = _count_in(times, offsets, b_lo, t_next).sum(axis=0)
    first = np.searchsorted(onsets, t_s - trailing_ms, side="left")
    last = np.searchsorted(onsets, t_s - response_ms, side="right")  # exclusive
    # Only the last scored pulse can have t_{p+1} > t; its spurious count stops at t.
    k_last = np.maximum(last - 1, 0)
    trunc = np.minimum(t_next[k_last], t_s)
    spurious_last = _count_in(times, offsets, b_lo[k_last], np.maximum(trunc, b_lo[k_last])).sum(axis=0)
    err_cum = np.concatenate(([0], np.cumsum(wrong_count + spurious_full)))
    prev = initial
    for i in range(t_s.size):
        n_p = last[i] - first[i]
        if n_p <= 0:
            out[i] = prev
            continue
        errors = err_cum[last[i]] - err_cum[first[i]] - spurious_full[k_last[i]] + spurious_last[i]
        out[i] = prev = errors / (n_p * n_cells)
    return out


def running_beta_power(
    gpi_v_mv: np.ndarray,
    sample_ends: np.ndarray,
    *,
    trailing_samples: int = int(TRAILING_MS),
    min_samples: int = 100,
    fs_hz: float = GPI_FS_HZ,
    band_hz: tuple[float, float] = BETA_BAND_HZ,
) -> np.ndarray:
    """Windowed beta β(t) for a batch of brains (mdp.md §2).

    ``gpi_v_mv`` has shape (B, n_samples, n_cells) at ``fs_hz``; ``sample_ends`` are exclusive sample indices:
    β at sample_ends[k] uses samples [max(0, end - trailing_samples), end) (the trailing 1000 ms at 1 kHz; fewer
    only at the very start of a brain's life, never fewer than ``min_samples``). Returns (B, len(sample_ends)).
    """
    v = np.asarray(gpi_v_mv)
    if v.ndim != 3:
        raise ValueError(f"gpi_v_mv must have shape (B, n_samples, n_cells), got {v.shape}")
    ends = np.asarray(sample_ends, dtype=np.int64).ravel()
    if ends.size and (ends.min() < min_samples or ends.max() > v.shape[1]):
        raise ValueError(f"sample_ends must lie in [{min_samples}, {v.shape[1]}], got [{ends.min()}, {ends.max()}]")
    out = np.empty((v.shape[0], ends.size), dtype=np.float64)
    full = ends >= trailing_samples
    if full.any():
        out[:, full] = _sliding_band_power(v, ends[full], trailing_samples, fs_hz, band_hz).mean(axis=-1)
    for k in np.flatnonzero(~full):
        out[:, k] = band_power(v[:, : ends[k], :], fs_hz, band_hz, axis=-2).mean(axis=-1)
    return out


def _sliding_band_power(
    v: np.ndarray, ends: np.ndarray, n: int, fs_hz: float, band_hz: tuple[float, float]
) -> np.ndarray:
    """``band_power`` of the segments v[:, e - n : e, :] for every e in ``ends``: (B, len(ends), n_cells).

    Same numbers as the direct form (to rounding), at a fraction of the cost for overlapping segments: the periodic
    Hann window is 0.5 − 0.25·e^{+iωn} − 0.25·e^{−iωn}, so a windowed bin k is 0.5·D_k − 0.25·(D_{k−1} + D_{k+1})
    in terms of unwindowed bins D_j, and those are differences of a running sum of x·e^{−2πijm/n} taken over
    blocks of L = gcd(n, ends, ...) samples. The mean removal touches D_0 only (set to 0).
    """
    freqs, _, scale = _band_dft(n, float(fs_hz), (float(band_hz[0]), float(band_hz[1])))
    k = np.rint(freqs * n / fs_hz).astype(np.int64)
    if k[0] < 1:  # D_{-1} would be needed; the direct form handles a band that starts at DC
        segs = np.stack([v[:, e - n : e, :] for e in ends], axis=1)
        return band_power(segs, fs_hz, band_hz, axis=-2)
    first = int(ends.min()) - n
    L = int(np.gcd.reduce(np.concatenate([[n], ends - first])))
    j = np.arange(k[0] - 1, k[-1] + 2)
    omega = 2.0 * np.pi * j / n
    r = np.arange(L)
    n_blocks = (int(ends.max()) - first) // L
    blocks = v[:, first : first + n_blocks * L, :].reshape(v.shape[0], n_blocks, L, v.shape[2])
    blocks = np.ascontiguousarray(np.swapaxes(blocks, 2, 3), dtype=np.float64)  # (B, n_blocks, cells, L)
    J = j.size
    cs = blocks @ np.concatenate([np.cos(np.outer(r, omega)), np.sin(np.outer(r, omega))], axis=1)
    z = (cs[..., :J] - 1j * cs[..., J:]) * np.exp(-1j * np.outer(L * np.arange(n_blocks), omega))[None, :, None, :]
    y = np.concatenate([np.zeros_like(z[:, :1]), np.cumsum(z, axis=1)], axis=1)
    lo = (ends - n - first) // L
    hi = (ends - first) // L
    d = (y[:, hi] - y[:, lo]) * np.exp(1j * np.outer(ends - n - first, omega))[None, :, None, :]  # (B, E, cells, J)
    d[..., j == 0] = 0.0
    x = 0.5 * d[..., 1:-1] - 0.25 * (d[..., :-2] + d[..., 2:])
    psd = (x.real**2 + x.imag**2) * scale
    return np.trapezoid(psd, freqs, axis=-1)
