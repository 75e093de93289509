"""Offline policy evaluation: the IS family, DEIS, FQE, DR/WDR, metrics and the small-MDP toolkit (ope.md).

The estimators that take a Trajectories object live in same-named modules: ``dbsope.ope.deis.deis``,
``dbsope.ope.fqe.fqe``, ``dbsope.ope.dr.dr`` / ``dbsope.ope.dr.wdr`` (``dbsope.ope.deis`` here is the module).
"""

from dbsope.ope import deis, dr, fqe, importance, metrics, tabular
from dbsope.ope.deis import DEISConfig, DEISResult, DensityRatio, fit_density_ratio
from dbsope.ope.dr import DRConfig, DRResult, doubly_robust
from dbsope.ope.fqe import FQEConfig, FQEResult
from dbsope.ope.importance import ISResult, importance_sampling, pdis, pdwis, target_logp, tis, wis

__all__ = [
    "deis",
    "dr",
    "fqe",
    "importance",
    "metrics",
    "tabular",
    "DEISConfig",
    "DEISResult",
    "DensityRatio",
    "fit_density_ratio",
    "DRConfig",
    "DRResult",
    "doubly_robust",
    "FQEConfig",
    "FQEResult",
    "ISResult",
    "importance_sampling",
    "pdis",
    "pdwis",
    "tis",
    "wis",
    "target_logp",
]
