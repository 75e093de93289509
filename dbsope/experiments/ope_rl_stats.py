"""Statistics of Algorithm 1 runs (Fig. 11, §5.2): the per-visit curves, the paper's claim (OPE-guided above the
random baseline, per visit and paired by seed), the regret of the selections and the cost totals.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dbsope.experiments.ope_rl_config import METHODS
from dbsope.experiments.ope_rl_state import COST_FIELDS, RunResult


def curves(runs: dict[tuple[str, int], RunResult], value: str = "return_undiscounted") -> dict[str, dict[str, Any]]:
    """Per method: visit episodes, the per-seed values (n_seeds, K), their mean and std over seeds (Fig. 11)."""
    out: dict[str, dict[str, Any]] = {}
    for method in METHODS:
        mine = sorted((s, r) for (m, s), r in runs.items() if m == method)
        if not mine:
            continue
        vals = np.stack([r[value] for _, r in mine])
        out[method] = {
            "episode": mine[0][1]["visit_episode"],
            "seeds": [s for s, _ in mine],
            "values": vals,
            "mean": vals.mean(axis=0),
            "std": vals.std(axis=0),
        }
    return out


def claim_check(runs: dict[tuple[str, int], RunResult], from_episode: int) -> dict[str, Any]:
    """The §5.2 claim: the OPE-guided curve above the random baseline at every visit from ``from_episode`` on.

    Per visit: both means and the per-seed differences (OPE − random, paired by seed). Paired comparison over the
    seeds: each seed's mean difference over those visits, their mean and std, how many are positive, and a paired
    t-test (two-sided; scipy.stats.ttest_rel on the per-seed means). Also the paper's stronger wording: the OPE mean
    above the best mean the baseline reached at any visit.
    """
    c = curves(runs)
    if "ope" not in c or "random" not in c:
        raise ValueError("claim_check needs runs of both methods ('ope' and 'random')")
    ope, rnd = c["ope"], c["random"]
    seeds = sorted(set(ope["seeds"]) & set(rnd["seeds"]))
    if not seeds:
        raise ValueError("claim_check needs at least one seed run with both methods")
    vo = np.stack([ope["values"][ope["seeds"].index(s)] for s in seeds])
    vr = np.stack([rnd["values"][rnd["seeds"].index(s)] for s in seeds])
    ep = ope["episode"]
    late = ep >= from_episode
    if not late.any():
        raise ValueError(f"no visit at or after episode {from_episode} (visits {ep.tolist()})")
    diff = vo[:, late] - vr[:, late]
    per_seed = diff.mean(axis=1)
    t_stat, p_value = float("nan"), float("nan")
    if len(seeds) >= 2 and np.ptp(per_seed) > 0:
        from scipy.stats import ttest_rel

        res = ttest_rel(vo[:, late].mean(axis=1), vr[:, late].mean(axis=1))
        t_stat, p_value = float(res.statistic), float(res.pvalue)
    return {
        "from_episode": from_episode,
        "seeds": seeds,
        "visit_episode": ep[late].tolist(),
        "ope_mean": vo[:, late].mean(axis=0).tolist(),
        "random_mean": vr[:, late].mean(axis=0).tolist(),
        "diff_per_seed": diff.tolist(),
        "diff_mean": diff.mean(axis=0).tolist(),
        "above_at_every_visit": bool(np.all(vo[:, late].mean(axis=0) > vr[:, late].mean(axis=0))),
        "visits_above": int(np.sum(vo[:, late].mean(axis=0) > vr[:, late].mean(axis=0))),
        "n_visits": int(late.sum()),
        "per_seed_mean_diff": per_seed.tolist(),
        "seeds_positive": int(np.sum(per_seed > 0)),
        "paired_mean_diff": float(per_seed.mean()),
        "paired_std_diff": float(per_seed.std(ddof=1)) if len(seeds) > 1 else float("nan"),
        "paired_t": t_stat,
        "paired_p_two_sided": p_value,
        "ope_above_best_random_mean": bool(np.all(vo[:, late].mean(axis=0) > vr.mean(axis=0).max())),
    }


def regret_summary(runs: dict[tuple[str, int], RunResult]) -> dict[str, dict[str, Any]]:
    """Per method with evaluated truths: selection episodes, regret of each selection (n_seeds, S), the expected
    regret of a uniform pick among the same candidates, the DL-MDP's rank correlation, means and stds."""
    out: dict[str, dict[str, Any]] = {}
    for method in METHODS:
        mine = sorted((s, r) for (m, s), r in runs.items() if m == method)
        if not mine or not all(np.isfinite(r["regret"]).all() and r["regret"].size for _, r in mine):
            continue
        reg = np.stack([r["regret"] for _, r in mine])
        uni = np.stack([r["regret_uniform"] for _, r in mine])
        rho = np.stack([r["rank_corr"] for _, r in mine])
        out[method] = {
            "episode": mine[0][1]["selection_episode"],
            "seeds": [s for s, _ in mine],
            "regret": reg,
            "regret_uniform": uni,
            "rank_corr": rho,
            "regret_mean": reg.mean(axis=0),
            "regret_std": reg.std(axis=0),
            "regret_uniform_mean": uni.mean(axis=0),
            "regret_uniform_std": uni.std(axis=0),
            "chosen_best_fraction": float(np.mean(reg <= 0.0)),
        }
    return out


def cost_summary(runs: dict[tuple[str, int], RunResult]) -> dict[str, dict[str, float]]:
    """Per method: the cost counters summed over its seeds, plus the total over all runs."""
    out: dict[str, dict[str, float]] = {}
    for (m, _), r in runs.items():
        tot = out.setdefault(m, {k: 0.0 for k in COST_FIELDS})
        for k in COST_FIELDS:
            tot[k] += r.cost.get(k, 0.0)
    out["total"] = {k: sum(v[k] for m, v in out.items()) for k in COST_FIELDS}
    return out
