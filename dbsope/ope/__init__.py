"""Offline policy evaluation: the IS family, DEIS, FQE, DR/WDR, metrics and the small-MDP toolkit (ope.md).

Every estimator speaks one protocol (``dbsope.ope.base.Estimator``: ``fit(trajectories)``, then
``estimate(policies)`` → ``EstimateResult``) and is named in ``dbsope.ope.registry``::

    from dbsope.ope import registry
    from dbsope.ope.base import EstimatorContext
    est = registry.family("is").make({}, EstimatorContext(horizon=15, seed=0))
    result = est.fit(trajectories).estimate([pi_1, pi_2])
    result.values("pdwis")                       # [V̂(π_1), V̂(π_2)], raw discounted returns

The estimators that take a Trajectories object live in same-named modules: ``dbsope.ope.deis.deis``,
``dbsope.ope.fqe.fqe``, ``dbsope.ope.dr.dr`` / ``dbsope.ope.dr.wdr`` (``dbsope.ope.deis`` here is the module).
"""

from dbsope.ope import base, deis, dr, fqe, importance, metrics, registry, tabular
from dbsope.ope.base import EstimateResult, Estimator, EstimatorContext, TargetEstimate
from dbsope.ope.deis import DEISConfig, DEISResult, DensityRatio, fit_density_ratio
from dbsope.ope.dr import DRConfig, DRResult, doubly_robust
from dbsope.ope.fqe import FQEConfig, FQEResult
from dbsope.ope.importance import ISResult, importance_sampling, pdis, pdwis, target_logp, tis, wis

__all__ = [
    "base",
    "registry",
    "Estimator",
    "EstimateResult",
    "EstimatorContext",
    "TargetEstimate",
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
