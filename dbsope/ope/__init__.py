"""Offline policy evaluation: the IS family, DEIS, FQE, DR/WDR, metrics and the small-MDP toolkit (ope.md)."""

from dbsope.ope import importance, tabular
from dbsope.ope.importance import ISResult, importance_sampling, pdis, pdwis, target_logp, tis, wis

__all__ = [
    "importance",
    "tabular",
    "ISResult",
    "importance_sampling",
    "pdis",
    "pdwis",
    "tis",
    "wis",
    "target_logp",
]
