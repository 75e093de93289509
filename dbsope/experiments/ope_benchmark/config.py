"""The configuration of Experiment 5.1 (paper §5.1; mdp.md §6): ``OPEBenchmarkConfig``, its profiles and the
per-problem settings, ``benchmark_config`` and ``with_precision``."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Literal

from dbsope.agents import training as tr
from dbsope.agents.mixture import MIXTURE_WEIGHTS
from dbsope.config import KEY_NEUTRAL, resolve
from dbsope.experiments import ope_estimates as est
from dbsope.experiments import ope_targets as tg
from dbsope.versions import check_precision


@dataclass(frozen=True)
class OPEBenchmarkConfig:
    """Everything Experiment 5.1 of one problem depends on (profiles in ``PROFILES``; mdp.md §6)."""

    problem: Literal["pattern", "frequency"]
    training: tr.TrainingConfig
    """The controllers' training run (paper: 4 configs × 50 episodes × 200 steps on the BGM)."""
    train_if_missing: bool
    """Train the controllers when a stage needs them and their checkpoints are not stored (else an error)."""
    behaviour_episode: int = 10
    """μ_i = the checkpoint after this many training episodes (paper: 10)."""
    target_episode: int | None = None
    """π_i = the checkpoint after this many episodes; None: the training run's last (paper: 50)."""
    behaviour_exploration: float | None = None
    """μ_i's exploration: ε of the ε-greedy DQN (frequency) or σ of the actor's score noise (pattern); None: the
    agents' own (0.1, mdp.md §5). The paper-profile frequency run sets ε = 1 (``PROBLEM_SETTINGS``, README
    "Constants")."""
    mixture_weights: tuple[float, ...] = MIXTURE_WEIGHTS
    behaviour_periodic_weight: float = field(default=0.0, metadata=KEY_NEUTRAL)
    """Pattern only: μ_i = w·(periodic 45 Hz + score noise) + (1 − w)·checkpoint (``tg.PolicySpec``); 0: the
    checkpoint alone. The paper-profile pattern run sets w = 0.8 (``PROBLEM_SETTINGS``, README "Constants")."""
    n_repetitions: int = 3
    n_behaviour_episodes: int = 15
    behaviour_horizon: int = 200
    data_sizes: tuple[int, ...] = (3, 6, 9, 12, 15)
    """Episodes per behaviour of each data size (|ρ^μ| = 4 · k · behaviour_horizon)."""
    n_gt_episodes: int = 50
    gt_tolerance: float = 1e-4
    """T_gt = the smallest T with γ^T·max|r|/(1 − γ) ≤ gt_tolerance (mdp.md §6)."""
    families: tuple[str, ...] = est.FAMILIES
    estimators: est.EstimatorSettings = field(default_factory=est.EstimatorSettings)
    n_bootstrap: int = 2000
    train_seed: int = 0
    seed: int = 0
    """Seed of the behaviour data, the ground-truth brains, the estimators and the bootstrap (SeedSequence streams)."""

    def __post_init__(self) -> None:
        if self.problem not in tr.PROBLEMS:
            raise ValueError(f"problem must be one of {list(tr.PROBLEMS)}, got {self.problem!r}")
        last = self.training.n_episodes
        target = last if self.target_episode is None else self.target_episode
        if not 1 <= self.behaviour_episode < target <= last:
            raise ValueError(
                f"need 1 <= behaviour_episode ({self.behaviour_episode}) < target_episode ({target}) "
                f"<= training.n_episodes ({last})"
            )
        for name in ("n_repetitions", "n_behaviour_episodes", "behaviour_horizon", "n_gt_episodes", "n_bootstrap"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.n_gt_episodes < 2:
            raise ValueError(f"n_gt_episodes must be >= 2 (for a standard error), got {self.n_gt_episodes}")
        if (
            not self.data_sizes
            or any(not 1 <= k <= self.n_behaviour_episodes for k in self.data_sizes)
            or list(self.data_sizes) != sorted(set(self.data_sizes))
        ):
            raise ValueError(
                f"data_sizes must be increasing episode counts in [1, n_behaviour_episodes="
                f"{self.n_behaviour_episodes}], got {self.data_sizes}"
            )
        for f in self.families:
            est.check_family(f)
        tg.check_exploration(self.problem, self.behaviour_exploration)
        tg.check_periodic_weight(self.problem, self.behaviour_periodic_weight)
        if not self.gt_tolerance > 0:
            raise ValueError(f"gt_tolerance must be > 0, got {self.gt_tolerance}")

    @property
    def last_episode(self) -> int:
        return self.training.n_episodes if self.target_episode is None else self.target_episode

    @property
    def methods(self) -> list[str]:
        return [m for f in self.families for m in est.FAMILY_METHODS[f]]


PROFILES = {
    "smoke": {
        "training": {"n_episodes": 2, "horizon": 3, "simulator": "synthetic"},
        "train_if_missing": True,
        "behaviour_episode": 1,
        "n_repetitions": 2,
        "n_behaviour_episodes": 3,
        "behaviour_horizon": 4,
        "data_sizes": (1, 2, 3),
        "n_gt_episodes": 2,
        "gt_tolerance": 0.05,
        "n_bootstrap": 20,
        "estimators": {
            "dlmdp_steps": 20,
            "dlmdp_batch_size": 32,
            "dlmdp_eval_every": 10,
            "model_rollouts": 3,
            "deis_steps": 4,
            "deis_batch_size": 32,
            "fqe_iterations": 2,
            "fqe_steps_per_iteration": 3,
            "fqe_batch_size": 32,
            "fqe_action_samples": 2,
            "plus_steps": 20,
            "plus_eval_every": 10,
            "plus_rollouts": 10,
        },
    },
    "paper": {"training": {"n_episodes": 50, "horizon": 200}, "train_if_missing": False},
}
"""``smoke``: the whole pipeline in seconds on the synthetic stand-in simulator (tiny sizes); ``paper``: mdp.md §6."""


PROBLEM_SETTINGS: dict[str, dict[str, dict[str, Any]]] = {
    "paper": {"frequency": {"behaviour_exploration": 1.0}, "pattern": {"behaviour_periodic_weight": 0.8}},
}
"""Per-(profile, problem) settings on top of ``PROFILES``. At the paper profile the checkpoints' own behaviour forms
would leave the 20 targets within noise of each other, so frequency logs its behaviour data with ε = 1 (then
π_{i,c} is the ε-greedy π_i with ε = 1 − c) and pattern mixes the periodic 45 Hz pattern into μ_i with weight 0.8.
The previews behind both choices are in the README (its section "Constants the paper does not give")."""


def benchmark_config(problem: str, profile: str = "smoke", **overrides: Any) -> OPEBenchmarkConfig:
    """The config of ``problem`` at ``profile`` with per-field overrides (None: from the profile and
    ``PROBLEM_SETTINGS``)."""
    given = {k: v for k, v in overrides.items() if v is not None}  # None must not hide a PROBLEM_SETTINGS value
    settings = PROBLEM_SETTINGS.get(profile, {}).get(problem, {})
    return resolve(OPEBenchmarkConfig, PROFILES, profile, overrides={**settings, **given, "problem": problem})


def with_precision(cfg: OPEBenchmarkConfig, precision: str) -> OPEBenchmarkConfig:
    """``cfg`` with every simulating stage (its controllers' training, behaviour data, ground truth, ξ_β) on the
    kernel of ``precision`` ("float64" or the opt-in "float32", ``dbsope.envs.core.EnvConfig.precision``)."""
    check_precision(precision)
    return replace(cfg, training=replace(cfg.training, precision=precision))
