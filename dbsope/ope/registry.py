"""Every off-policy estimator of the project, by name (ope.md §2-5).

A :class:`Family` is the unit of work and of storage: one :class:`~dbsope.ope.base.Estimator` object, one fit,
one ``ope_estimates`` artifact per (repetition, data size); it reports one or more :class:`Method` s. Its
``settings`` are the ``EstimatorSettings`` fields its numbers depend on (the artifact's key holds exactly these),
``build`` the ``module:callable`` that makes the estimator from ``(params, context)``, imported only when used
(the IS family never imports torch). Adding an estimator means one module and one line in ``FAMILIES``; its code
version goes to ``dbsope.versions.ESTIMATORS``.

Method names are the one name of an estimator everywhere (artifacts, tables, sidecars); ``label`` is how the
figures and tables print it. ``role``: "paper" for the three estimators of the paper's Figs. 9-10, "extra" for
the project's additions drawn in the figures' bottom row, "reference" for those only tabulated. ``order`` sorts
the legends.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from dbsope.ope.base import Estimator, EstimatorContext

Role = Literal["paper", "extra", "reference"]
ROLES: tuple[str, ...] = ("paper", "extra", "reference")
_MODEL_SETTINGS = ("dlmdp_steps", "dlmdp_batch_size", "dlmdp_eval_every", "dlmdp_patience", "model_rollouts")


@dataclass(frozen=True)
class Method:
    """One estimator as reported: its name, printed label, role in the figures and legend order."""

    name: str
    label: str
    role: Role
    order: int

    def __post_init__(self) -> None:
        if self.role not in ROLES:
            raise ValueError(f"Method.role must be one of {list(ROLES)}, got {self.role!r}")


@dataclass(frozen=True)
class Family:
    """Estimators sharing one fit and one artifact (module docstring)."""

    name: str
    methods: tuple[Method, ...]
    settings: tuple[str, ...]
    build: str
    needs_action: bool = False
    """Whether the estimator needs the action encoding (``EstimatorContext.action``)."""

    @property
    def method_names(self) -> tuple[str, ...]:
        return tuple(m.name for m in self.methods)

    def make(self, params: Mapping[str, int], context: EstimatorContext) -> Estimator:
        """The estimator, unfitted; ``params`` must hold exactly ``settings``."""
        if set(params) != set(self.settings):
            raise ValueError(f"family {self.name!r} takes settings {sorted(self.settings)}, got {sorted(params)}")
        module, _, attr = self.build.partition(":")
        est = getattr(importlib.import_module(module), attr)(params, context)
        if tuple(est.methods) != self.method_names:
            raise RuntimeError(f"{self.build} reports {est.methods}, the registry says {self.method_names}")
        return est  # type: ignore[no-any-return]


FAMILIES: tuple[Family, ...] = (
    Family(
        "dlmdp",
        (Method("dlmdp", "DL-MDP (ours, paper)", "paper", 0),),
        _MODEL_SETTINGS,
        "dbsope.ope.adapters:dlmdp",
        needs_action=True,
    ),
    Family(
        "is",
        (
            Method("pdis", "PDIS", "extra", 7),
            Method("pdwis", "PDWIS", "paper", 2),
            Method("tis", "trajectory IS", "reference", 9),
            Method("wis", "WIS", "extra", 8),
        ),
        (),
        "dbsope.ope.adapters:ImportanceSampling",
    ),
    Family(
        "deis",
        (Method("deis", "DEIS [32]", "paper", 1),),
        ("deis_steps", "deis_batch_size"),
        "dbsope.ope.adapters:DensityRatioIS",
    ),
    Family(
        "fqe",
        (Method("fqe", "FQE", "extra", 3), Method("dr", "DR", "extra", 4), Method("wdr", "WDR", "extra", 5)),
        ("fqe_iterations", "fqe_steps_per_iteration", "fqe_batch_size", "fqe_action_samples"),
        "dbsope.ope.adapters:FittedQ",
    ),
    Family(
        "feedforward",
        (Method("feedforward", "feed-forward model", "extra", 6),),
        _MODEL_SETTINGS,
        "dbsope.ope.adapters:feedforward",
        needs_action=True,
    ),
    Family("tpdis", (Method("tpdis", "TPDIS", "extra", 10),), (), "dbsope.ope.truncated:TruncatedPDIS"),
    Family(
        "dlmdp_plus",
        (Method("dlmdp_plus", "DL-MDP+", "extra", 11),),
        ("plus_steps", "plus_eval_every", "plus_patience", "plus_rollouts"),
        "dbsope.ope.adapters:LearnedModelPlus",
        needs_action=True,
    ),
)
"""Every family, in the order of the stored plan (the order of a run's estimate artifacts enters the metric
table's key: append new families at the end)."""


def family(name: str) -> Family:
    for f in FAMILIES:
        if f.name == name:
            return f
    raise ValueError(f"estimator family must be one of {[f.name for f in FAMILIES]}, got {name!r}")


def methods() -> tuple[Method, ...]:
    """Every method of every family, in legend order."""
    return tuple(sorted((m for f in FAMILIES for m in f.methods), key=lambda m: m.order))


def method_names(role: str | None = None) -> tuple[str, ...]:
    """The method names (of ``role`` only, if given), in legend order."""
    if role is not None and role not in ROLES:
        raise ValueError(f"role must be one of {list(ROLES)} or None, got {role!r}")
    return tuple(m.name for m in methods() if role is None or m.role == role)


def labels() -> dict[str, str]:
    return {m.name: m.label for m in methods()}


def check_unique() -> None:
    """Family and method names are unique, and so are the legend orders."""
    names = [m.name for m in methods()]
    fams = [f.name for f in FAMILIES]
    orders = [m.order for m in methods()]
    for what, xs in (("method", names), ("family", fams), ("order", orders)):
        dup = sorted({x for x in xs if xs.count(x) > 1})
        if dup:
            raise RuntimeError(f"duplicate estimator {what}s in the registry: {dup}")


def describe() -> list[dict[str, Any]]:
    """The registry as rows (family, method, label, role, settings) for a README table or a sidecar."""
    return [
        {"family": f.name, "method": m.name, "label": m.label, "role": m.role, "settings": list(f.settings)}
        for f in FAMILIES
        for m in f.methods
    ]


check_unique()
