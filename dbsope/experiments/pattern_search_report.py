"""The sidecar, tables and verdict of ``notebooks/fig05_pattern_search.ipynb`` (issue 19), from ``run_plan``'s output.

The claim checked is the paper's (§3.1, Figs. 5-7): with 45-Hz-equivalent pulses (90 per 2-s window) a pattern
controller brings EI and beta power to healthy levels, i.e. below ξ_e = 0.1 and ξ_β (eq. 4's thresholds). A fixed
pattern is what an open-loop answer can do; the searched best bounds what the pattern MDP's controllers were shown
to reach, not what a closed loop could.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dbsope.experiments.pattern_search_plan import PatternSearchConfig


def grid_key(grid_ms: float) -> str:
    return f"{grid_ms:g}"


def build_sidecar(cfg: PatternSearchConfig, plan: dict[str, Any], xi_e: float, xi_beta_mv2: float) -> dict[str, Any]:
    """The JSON numbers: ``best_patterns`` per grid, the efficiency curve, references, progress and the verdict."""
    searches = plan["searches"]
    best = {}
    for g in cfg.grids_ms:
        name = min(
            (n for n in searches if n.startswith(f"g{g:g}_k{cfg.n_pulses}")), key=lambda n: searches[n]["train_score"]
        )
        s = searches[name]
        best[grid_key(g)] = {
            "search": name,
            "train_score": s["train_score"],
            "onsets_ms": s["onsets_ms"],
            "n_pulses": s["n_pulses"],
            "grid_ms": g,
            "heldout_e_bar": s["heldout"]["e_bar"],
            "heldout_beta_bar": s["heldout"]["beta_bar"],
            "heldout_per_brain_e_bar": s["heldout"]["per_brain_e_bar"],
            "heldout_per_brain_beta_bar": s["heldout"]["per_brain_beta_bar"],
            "train_e_bar": s["train_e_bar"],
            "train_beta_bar": s["train_beta_bar"],
            "train_min_e_bar_any_beta": float(s["progress"]["min_e_bar_any_beta"][-1]),
            "search_seeds": list(cfg.train_seeds),
            "validation_seeds": list(cfg.heldout_seeds),
            "cem_seed": cfg.seed,
            "n_patterns_evaluated": s["n_patterns_evaluated"],
        }
    g0 = cfg.grids_ms[0]
    efficiency = []
    for k in (cfg.n_pulses, *cfg.efficiency_pulses):
        name = best[grid_key(g0)]["search"] if k == cfg.n_pulses else f"g{g0:g}_k{k}"
        s, per = searches[name], plan["periodic"][k]
        efficiency.append(
            {
                "n_pulses": k,
                "pulses_per_s": k * 1000.0 / cfg.window_ms,
                "best_heldout_e_bar": s["heldout"]["e_bar"],
                "best_heldout_beta_bar": s["heldout"]["beta_bar"],
                "periodic_hz": k * 1000.0 / cfg.window_ms,
                "periodic_heldout_e_bar": per["e_bar"],
                "periodic_heldout_beta_bar": per["beta_bar"],
                "best_onsets_ms": s["onsets_ms"],
            }
        )
    refs = {name: {"e_bar": r["e_bar"], "beta_bar": r["beta_bar"]} for name, r in plan["references"].items()}
    progress = {
        name: {**s["progress"], "grid_ms": s["grid_ms"], "n_pulses": s["n_pulses"]} for name, s in searches.items()
    }
    side = {
        "best_patterns": best,
        "efficiency": efficiency,
        "references": refs,
        "progress": progress,
        "n_patterns_evaluated": plan["n_patterns_evaluated"],
        "n_patterns_evaluated_per_search": {n: s["n_patterns_evaluated"] for n, s in searches.items()},
        "thresholds": {"xi_e": xi_e, "xi_beta_mv2": xi_beta_mv2},
    }
    side["verdict"] = verdict_rows(side, cfg)
    return side


def _holds(ok: bool, partly: bool) -> str:
    return "holds" if ok else ("partly" if partly else "does not hold")


def verdict_rows(side: dict[str, Any], cfg: PatternSearchConfig) -> list[dict[str, str]]:
    """Claim / this run / verdict rows, from the sidecar's numbers only (held-out means; "healthy" = within 2 sd of
    the held-out healthy brains without DBS)."""
    xi_e, xi_b = side["thresholds"]["xi_e"], side["thresholds"]["xi_beta_mv2"]
    bp = side["best_patterns"]
    g0 = grid_key(cfg.grids_ms[0])
    e0, be0 = bp[g0]["heldout_e_bar"], bp[g0]["heldout_beta_bar"]

    def below(v: dict[str, Any]) -> tuple[int, int]:
        e, b = np.asarray(v["heldout_per_brain_e_bar"]), np.asarray(v["heldout_per_brain_beta_bar"])
        return int(np.sum((e < xi_e) & (b < xi_b))), len(e)

    n0, n_brains = below(bp[g0])
    healthy = side["references"]["healthy_no_dbs"]
    h_e = healthy["e_bar"]["mean"] + 2 * healthy["e_bar"]["sd"]
    h_b = healthy["beta_bar"]["mean"] + 2 * healthy["beta_bar"]["sd"]
    gb, vb = min(bp.items(), key=lambda kv: kv[1]["heldout_e_bar"]["mean"])
    eb, bb = vb["heldout_e_bar"], vb["heldout_beta_bar"]
    nb, _ = below(vb)
    fine = [g for g in bp if g != g0]
    eff = side["efficiency"]
    refs = {n: r for n, r in side["references"].items() if n.startswith("bursts_")}
    ref_name, ref = min(refs.items(), key=lambda kv: kv[1]["e_bar"]["mean"])

    def both(e: dict[str, float], b: dict[str, float]) -> bool:
        return e["mean"] < xi_e and b["mean"] < xi_b

    per_ok = [x["n_pulses"] for x in eff if both(x["periodic_heldout_e_bar"], x["periodic_heldout_beta_bar"])]
    pat_ok = [x["n_pulses"] for x in eff if both(x["best_heldout_e_bar"], x["best_heldout_beta_bar"])]
    fine_ok = both(eb, bb) and gb != g0
    per_txt = (
        f"periodic DBS needs {per_ok[0] * 1000.0 / cfg.window_ms:g} Hz ({per_ok[0]} pulses / 2 s)"
        if per_ok
        else f"no periodic rate up to {eff[-1]['periodic_hz']:g} Hz reaches both"
    )
    pat_txt = f"searched {g0}-ms patterns need {pat_ok[0]}" if pat_ok else f"no {g0}-ms pattern searched reaches both"
    rows = [
        {
            "claim": f"a 45-Hz-equivalent pattern ({cfg.n_pulses} pulses / 2 s) on the MDP's {g0}-ms grid brings EI "
            f"below ξ_e = {xi_e:g} and beta below ξ_β = {xi_b:.2f} mV²",
            "this run": f"best held-out ē {e0['mean']:.3f} ± {e0['sd']:.3f}, β̄ {be0['mean']:.2f} ± {be0['sd']:.2f} "
            f"({n0} of {n_brains} brains below both)",
            "verdict": _holds(both(e0, be0), e0["mean"] < xi_e or be0["mean"] < xi_b),
        }
    ]
    if fine:
        rows.append(
            {
                "claim": f"… on a finer grid ({', '.join(fine)} ms)",
                "this run": f"best: {gb}-ms grid, held-out ē {eb['mean']:.3f} ± {eb['sd']:.3f}, β̄ "
                f"{bb['mean']:.2f} ± {bb['sd']:.2f} ({nb} of {n_brains} brains below both)",
                "verdict": _holds(both(eb, bb), eb["mean"] < xi_e or bb["mean"] < xi_b),
            }
        )
    rows[0]["this run"] += (
        f"; lowest held-out ē of any {g0}-ms pattern validated: {ref['e_bar']['mean']:.3f} "
        f"(hand-made {ref_name.split('_', 1)[1]}, β̄ {ref['beta_bar']['mean']:.2f})"
    )
    rows += [
        {
            "claim": "… i.e. to healthy levels",
            "this run": f"healthy, no DBS: ē {healthy['e_bar']['mean']:.3f} ± {healthy['e_bar']['sd']:.3f}, β̄ "
            f"{healthy['beta_bar']['mean']:.2f} ± {healthy['beta_bar']['sd']:.2f}; best ({gb} ms) ē "
            f"{eb['mean']:.3f}, β̄ {bb['mean']:.2f}",
            "verdict": _holds(eb["mean"] <= h_e and bb["mean"] <= h_b, eb["mean"] <= h_e or bb["mean"] <= h_b),
        },
        {
            "claim": "the same effect (ē < ξ_e and β̄ < ξ_β) with fewer pulses than periodic DBS",
            "this run": f"{per_txt}; {pat_txt}" + (f"; {cfg.n_pulses} on the {gb}-ms grid" if fine_ok else ""),
            "verdict": (
                "holds"
                if pat_ok and (not per_ok or pat_ok[0] < per_ok[0])
                else "partly"
                if fine_ok and (not per_ok or cfg.n_pulses < per_ok[0])
                else "does not hold"
            ),
        },
    ]
    return rows


def consequence_markdown(side: dict[str, Any], cfg: PatternSearchConfig) -> str:
    """Issue 19's point 4, decided by the held-out numbers: reachable on the MDP's grid, only on a finer one, or a
    cap."""
    xi_e = side["thresholds"]["xi_e"]
    bp = side["best_patterns"]
    g0 = grid_key(cfg.grids_ms[0])
    reach = [g for g, v in bp.items() if v["heldout_e_bar"]["mean"] < xi_e]
    best = min(bp.items(), key=lambda kv: kv[1]["heldout_e_bar"]["mean"])
    n = side["n_patterns_evaluated"]
    if g0 in reach:
        return (
            f"**Consequence.** A {cfg.n_pulses}-pulse pattern on the MDP's {g0}-ms grid reaches ē < ξ_e on "
            f"held-out brains ({bp[g0]['heldout_e_bar']['mean']:.3f}): the pattern controllers could earn r_a, "
            "so their exploration or parameterisation must be able to find such a pattern."
        )
    if reach:
        return (
            f"**Consequence.** Only a finer grid ({', '.join(reach)} ms) reaches ē < ξ_e with {cfg.n_pulses} "
            f"pulses; the MDP's {g0}-ms grid does not ({bp[g0]['heldout_e_bar']['mean']:.3f}): the MDP would "
            "need a finer action grid (more slots) to make r_a reachable."
        )
    return (
        f"**Consequence: a cap.** After {n} patterns evaluated, no {cfg.n_pulses}-pulse pattern on any grid "
        f"({', '.join(bp)} ms) reaches ē < ξ_e = {xi_e:g} on held-out brains; the best is the {best[0]}-ms grid's, "
        f"ē {best[1]['heldout_e_bar']['mean']:.3f} ± {best[1]['heldout_e_bar']['sd']:.3f}. With "
        f"45-Hz-equivalent pulses the pattern MDP earns at most r_b in this model, whatever the controller."
    )


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join([*lines, *("| " + " | ".join(r) + " |" for r in rows)])


def verdict_markdown(side: dict[str, Any]) -> str:
    return markdown_table(
        ["paper's claim", "this run", "verdict"],
        [[r["claim"], r["this run"], f"**{r['verdict']}**"] for r in side["verdict"]],
    )


def _pm(d: dict[str, float], fmt: str) -> str:
    return f"{d['mean']:{fmt}} ± {d['sd']:{fmt}}"


def burst_label(name: str, grid_ms: float) -> str:
    """ "45x2" → "45 bursts of 2 pulses" (the hand-made family of ``pattern_search_plan.burst_family``)."""
    n_bursts, length = (int(x) for x in name.split("x"))
    if length == 1:
        return f"{n_bursts} single pulses, evenly spaced on the {grid_ms:g}-ms grid"
    what = "one burst" if n_bursts == 1 else f"{n_bursts} bursts"
    return f"{what} of {length} pulses {grid_ms:g} ms apart"


def results_markdown(plan: dict[str, Any], window_ms: float = 2000.0, grid_ms: float = 10.0) -> str:
    """Every search (grid, k, evaluated, train and held-out numbers), periodic DBS and the references."""
    rows = [
        [
            f"{'local search' if 'start_slots' in s else 'search'}, {s['grid_ms']:g}-ms grid, {s['n_pulses']} pulses",
            str(s["n_patterns_evaluated"]),
            f"{s['train_e_bar']:.3f}",
            _pm(s["heldout"]["e_bar"], ".3f"),
            _pm(s["heldout"]["beta_bar"], ".2f"),
        ]
        for s in plan["searches"].values()
    ]
    rows += [
        [f"periodic {k * 1000.0 / window_ms:g} Hz", "", "", _pm(v["e_bar"], ".3f"), _pm(v["beta_bar"], ".2f")]
        for k, v in plan["periodic"].items()
    ]
    names = {"pd_no_dbs": "PD, no DBS", "healthy_no_dbs": "healthy, no DBS"}
    for name, v in plan["references"].items():
        label = names.get(name) or "hand-made: " + burst_label(name.split("_", 1)[1], grid_ms)
        rows.append([label, "", "", _pm(v["e_bar"], ".3f"), _pm(v["beta_bar"], ".2f")])
    return markdown_table(
        ["stimulation", "patterns evaluated", "train ē", "held-out ē (mean ± sd)", "held-out β̄ (mV²)"], rows
    )
