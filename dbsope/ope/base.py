"""The one interface every off-policy estimator speaks (ope.md §2-5), in the style of Open Bandit Pipeline's
``BaseOffPolicyEstimator`` and SCOPE-RL: ``fit(trajectories)`` on the logged data ρ^μ, then ``estimate(policies)``
for any number of targets, returning one :class:`EstimateResult`.

An estimator object stands for one *family*: the estimators that share one fit (FQE, DR and WDR share the Q fit;
PDIS, PDWIS, TIS and WIS share the importance weights), each reported under its method name. The registry
(``dbsope.ope.registry``) names every family, its methods and the settings its numbers depend on.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

from dbsope.data import Trajectories
from dbsope.policy import Policy


@dataclass(frozen=True)
class TargetEstimate:
    """V̂(π) of one target: the raw discounted return Σ_t γ^t r_t, its standard error where the estimator defines
    one (the model rollouts' Monte-Carlo error), and per-target diagnostics (ESS, bandwidth, TD loss)."""

    value: float
    stderr: float | None = None
    diagnostics: Mapping[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class EstimateResult:
    """Every method of a family for every target (``estimates[method][k]`` is target k's), plus the family's
    fit-level diagnostics (best step, wall times)."""

    estimates: Mapping[str, tuple[TargetEstimate, ...]]
    diagnostics: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        sizes = {m: len(v) for m, v in self.estimates.items()}
        if not sizes or len(set(sizes.values())) != 1:
            raise ValueError(f"EstimateResult needs the same number of targets for every method, got {sizes}")

    @property
    def methods(self) -> tuple[str, ...]:
        return tuple(self.estimates)

    @property
    def n_targets(self) -> int:
        return len(next(iter(self.estimates.values())))

    def values(self, method: str) -> list[float]:
        return [e.value for e in self.estimates[method]]

    def to_document(self) -> dict[str, Any]:
        """The JSON layout of an ``ope_estimates`` artifact: ``values`` (method → [V̂_k]), ``diagnostics`` (the
        fit-level ones, then each per-target diagnostic as a list over targets) and ``stderr`` (method → [SE_k]
        for the methods that define one)."""
        diag: dict[str, Any] = dict(self.diagnostics)
        for m, ests in self.estimates.items():
            for name in ests[0].diagnostics:
                if name in diag:
                    raise ValueError(f"diagnostic {name!r} of method {m!r} is reported twice")
                diag[name] = [e.diagnostics[name] for e in ests]
        stderr = {
            m: [e.stderr for e in ests] for m, ests in self.estimates.items() if any(e.stderr is not None for e in ests)
        }
        return {"values": {m: self.values(m) for m in self.estimates}, "diagnostics": diag, "stderr": stderr}


@dataclass(frozen=True)
class EstimatorContext:
    """What an estimator may need beyond the data: the horizon of model rollouts (T_gt, the ground truth's
    truncation), the seed of every learned part, and the action encoding of the model-based estimators
    (``dbsope.ope.dlmdp.ActionEncoding``; None where unused)."""

    horizon: int
    seed: int
    action: Any = None

    def __post_init__(self) -> None:
        if not isinstance(self.horizon, int) or self.horizon < 1:
            raise ValueError(f"EstimatorContext.horizon must be an int >= 1, got {self.horizon!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"EstimatorContext.seed must be an int >= 0, got {self.seed!r}")


class Estimator(Protocol):
    """``fit`` on the logged episodes, then ``estimate`` any targets (the same ``kind`` of actions as the data)."""

    methods: tuple[str, ...]

    def fit(self, trajectories: Trajectories) -> Estimator: ...

    def estimate(self, policies: Sequence[Policy]) -> EstimateResult: ...
