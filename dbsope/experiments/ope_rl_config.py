"""Configuration of Algorithm 1 (paper §4.2, §5.2, Appendix E; mdp.md §7): every parameter of a run
(``OpeRLConfig``, profiles), the environment and the candidates Π it implies, the DL-MDP settings of its OPE step,
and its random streams (SeedSequence spawn-key root 11), shared by both methods of a seed.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from dbsope.agents import training as tr
from dbsope.config import KEY_NEUTRAL, resolve
from dbsope.envs.calibration import resolved_reward
from dbsope.envs.core import DBSEnv, make_env
from dbsope.envs.rewards import RewardConfig
from dbsope.problems import PROBLEM_NAMES, control_problem, problem_of
from dbsope.versions import check_precision

ARTIFACT_KIND = "ope_rl_run"
METHODS: tuple[str, ...] = ("ope", "random")
_ALG1 = 11  # SeedSequence spawn-key root of this experiment (training uses 7, 8, 9; rollouts 0, 1)
_VISIT_BRAIN, _EXPLORE, _CHOICE, _FIRST_CHOICE, _DLMDP_FIT, _DLMDP_ROLLOUT = range(6)

# ---------------------------------------------------------------------------------------------------- config


@dataclass(frozen=True)
class OpeRLConfig:
    """Every parameter of the §5.2 experiment (profiles in ``PROFILES``; paper values in the comments).

    Constants the paper does not give, chosen here: the DL-MDP refit budget (``dlmdp_steps`` = 10 000 steps of
    256 tuples from scratch at every OPE episode: §5.1 used 80 000 steps on 12 000 tuples, B holds 200 to 2 000
    here, so ≥ 1 280 passes over B, and the held-out objective picks the checkpoint; the refits are the largest
    CPU cost of a run), ``dlmdp_chunk_steps`` (the visit episodes are cut into
    pseudo-episodes of this many steps for the model's held-out split, which needs ≥ 2 episodes while B holds one
    after the first visit), the regret evaluation sizes (``truth_*``).
    """

    n_episodes: int
    """max_epi (paper 50)."""
    horizon: int
    """max_iter: steps per visit episode (paper 200)."""
    f_patient: int = 5
    """The BGM is available at episodes epi ≡ 0 (mod f_patient) (paper 5)."""
    ope_lead_episodes: int = 1
    """OPE runs this many episodes before each visit (paper 1)."""
    problem: Literal["frequency", "pattern"] = "frequency"
    """"frequency": DQN candidates (§5.2); "pattern": the actor-critic variant (end of §4.2, updates 10-11)."""
    candidates: tuple[str, ...] = ()
    """Config names of Π (``dbsope.agents.training.config_names``); () means the problem's four."""
    methods: tuple[str, ...] = METHODS
    seeds: tuple[int, ...] = (0, 1, 2, 3)
    simulator: Literal["bgm", "synthetic"] = "bgm"
    xi_beta_mv2: float = float("nan")
    """ξ_β; NaN means the calibrated value."""
    warmup_windows: int = 1
    offline_updates_per_episode: int | None = None
    """Updates of every candidate per episode without the patient (Alg. 1 line 17); None: horizon × the agent's
    updates_per_step."""
    agent_batch_size: int | None = None
    """Override of the candidates' minibatch size (None: the agents' own, 64)."""
    agent_learning_starts: int | None = None
    """Override of the candidates' learning_starts (None: the agents' own, 64)."""
    dlmdp_steps: int = 10_000
    dlmdp_batch_size: int = 256
    dlmdp_eval_every: int = 500
    dlmdp_chunk_steps: int = 20
    dlmdp_latent_dim: int = 16
    ope_episodes: int = 50
    """DL-MDP rollouts per candidate (paper §5.1: 50)."""
    ope_horizon: int | None = None
    """Model rollout length; None: the T_gt truncation rule (mdp.md §6)."""
    truth_episodes: int = 3
    """Held-out BGM brains per candidate at every selection, for the regret (0: no regret evaluation)."""
    truth_steps: int = 15
    """T_gt of the held-out evaluation (γ = 0.5, |r| ≤ 1: tail ≤ 1e-4)."""
    truth_seed: int = 20222
    truth_for_random: bool = False
    """Also evaluate the candidates at the random baseline's selections (the OPE runs always are)."""
    claim_from_episode: int = 25
    """The paper's claim is checked at visits from this episode on (paper: ≥ 25)."""
    precision: Literal["float64", "float32"] = dataclasses.field(default="float64", metadata=KEY_NEUTRAL)
    """The BGM kernel's arithmetic (``dbsope.envs.core.EnvConfig.precision``; float32 is the opt-in fast kernel)."""

    def __post_init__(self) -> None:
        if self.n_episodes < 1 or self.horizon < 1:
            raise ValueError(f"n_episodes and horizon must be >= 1, got {self.n_episodes}, {self.horizon}")
        if self.f_patient < 2:
            raise ValueError(f"f_patient must be >= 2 (OPE runs between visits), got {self.f_patient}")
        if not 1 <= self.ope_lead_episodes < self.f_patient:
            raise ValueError(
                f"ope_lead_episodes must be in [1, f_patient - 1 = {self.f_patient - 1}], got {self.ope_lead_episodes}"
            )
        if self.problem not in PROBLEM_NAMES:
            raise ValueError(f"problem must be one of {list(PROBLEM_NAMES)}, got {self.problem!r}")
        names = self.candidate_names
        allowed = tr.config_names(self.problem)
        bad = [n for n in names if n not in allowed]
        if bad or len(set(names)) != len(names) or len(names) < 2:
            raise ValueError(f"candidates must be >= 2 distinct names from {allowed}, got {list(self.candidates)}")
        if not self.methods or len(set(self.methods)) != len(self.methods) or not set(self.methods) <= set(METHODS):
            raise ValueError(f"methods must be distinct names from {list(METHODS)}, got {list(self.methods)}")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds must be distinct integers (at least one), got {list(self.seeds)}")
        if self.simulator not in ("bgm", "synthetic"):
            raise ValueError(f"simulator must be 'bgm' or 'synthetic', got {self.simulator!r}")
        check_precision(self.precision)
        if not 1 <= self.dlmdp_chunk_steps <= self.horizon or self.horizon % self.dlmdp_chunk_steps:
            raise ValueError(f"dlmdp_chunk_steps must divide horizon={self.horizon}, got {self.dlmdp_chunk_steps}")
        for name in (
            "dlmdp_steps",
            "dlmdp_batch_size",
            "dlmdp_eval_every",
            "dlmdp_latent_dim",
            "truth_steps",
            "warmup_windows",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("offline_updates_per_episode", "agent_batch_size", "agent_learning_starts", "ope_horizon"):
            v = getattr(self, name)
            if v is not None and v < (0 if name == "offline_updates_per_episode" else 1):
                raise ValueError(
                    f"{name} must be None or >= {0 if name == 'offline_updates_per_episode' else 1}, got {v}"
                )
        if self.ope_episodes < 2:
            raise ValueError(f"ope_episodes must be >= 2, got {self.ope_episodes}")
        if self.truth_episodes < 0:
            raise ValueError(f"truth_episodes must be >= 0 (0: no regret evaluation), got {self.truth_episodes}")

    @property
    def candidate_names(self) -> tuple[str, ...]:
        return tuple(self.candidates) or tuple(tr.config_names(self.problem))

    @property
    def visit_episodes(self) -> tuple[int, ...]:
        """Episodes with the patient (Alg. 1 line 5): 0, f_patient, 2 f_patient, … < n_episodes."""
        return tuple(range(0, self.n_episodes, self.f_patient))

    @property
    def selection_episodes(self) -> tuple[int, ...]:
        """Episodes ending with an OPE selection (ope_lead_episodes before a visit; the last one returns π*)."""
        return tuple(e for e in range(self.n_episodes) if (e + self.ope_lead_episodes) % self.f_patient == 0)


PROFILES = {
    "smoke": {
        "n_episodes": 6,
        "horizon": 6,
        "f_patient": 3,
        "seeds": (0, 1),
        "agent_batch_size": 4,
        "agent_learning_starts": 4,
        "dlmdp_steps": 60,
        "dlmdp_batch_size": 32,
        "dlmdp_eval_every": 30,
        "dlmdp_chunk_steps": 3,
        "ope_episodes": 4,
        "truth_episodes": 1,
        "truth_steps": 1,
        "claim_from_episode": 3,
    },
    "paper": {"n_episodes": 50, "horizon": 200},
}


def experiment_config(profile: str = "smoke", **overrides: Any) -> OpeRLConfig:
    """The ``OpeRLConfig`` of a profile with optional per-field overrides (None: from the profile)."""
    return resolve(OpeRLConfig, PROFILES, profile, overrides=overrides)


def training_of(cfg: OpeRLConfig) -> tr.TrainingConfig:
    """The ``TrainingConfig`` whose environment the runs use (horizon, simulator, ξ_β, warm-up)."""
    return tr.TrainingConfig(
        n_episodes=cfg.n_episodes,
        horizon=cfg.horizon,
        simulator=cfg.simulator,
        xi_beta_mv2=cfg.xi_beta_mv2,
        warmup_windows=cfg.warmup_windows,
        precision=cfg.precision,
    )


def run_reward(cfg: OpeRLConfig, data_dir: str | Path | None) -> RewardConfig:
    """The reward the runs use, ξ_β resolved from the calibration in ``data_dir`` (the pipeline edge)."""
    return resolved_reward(tr.env_config(cfg.problem, training_of(cfg)), data_dir)


def reward_in_force(cfg: OpeRLConfig, data_dir: str | Path | None) -> dict[str, Any]:
    """The reward thresholds and levels the runs use (ξ_β resolved from the calibration), for figure sidecars."""
    return dataclasses.asdict(run_reward(cfg, data_dir))


def run_env(
    cfg: OpeRLConfig, reward: RewardConfig | None, horizon: int | None = None, n_threads: int | None = None
) -> DBSEnv:
    """The environment of the runs (``horizon``: another episode length, e.g. the held-out truth's T_gt)."""
    env_cfg = tr.env_config(cfg.problem, training_of(cfg), n_threads)
    return make_env(dataclasses.replace(env_cfg, horizon=horizon or cfg.horizon), reward)


def candidate_config(cfg: OpeRLConfig, name: str) -> tr.AgentConfig:
    """A candidate's agent config with the experiment's overrides (batch size, learning_starts)."""
    base = tr.agent_config(cfg.problem, name)
    changes: dict[str, int] = {}
    if cfg.agent_batch_size is not None:
        changes["batch_size"] = cfg.agent_batch_size
    if cfg.agent_learning_starts is not None:
        changes["learning_starts"] = cfg.agent_learning_starts
    return dataclasses.replace(base, **changes)


def new_candidates(cfg: OpeRLConfig, seed: int, state_scale: tuple[float, float]) -> list[tr.Agent]:
    """Π initialised (Alg. 1 line 1) from the same streams as ``training.new_agent`` for this seed."""
    problem = control_problem(cfg.problem)
    env_gamma = tr.env_config(cfg.problem, training_of(cfg)).gamma
    agents: list[tr.Agent] = []
    for name in cfg.candidate_names:
        agent_cfg = candidate_config(cfg, name)
        tr.check_gamma(agent_cfg, env_gamma, name)
        agents.append(problem.make_agent(agent_cfg, state_scale, tr.agent_seed_sequence(seed, name)))
    return agents


def action_encoding(cfg: OpeRLConfig, env: DBSEnv) -> Any:
    """The DL-MDP's encoding of the executed actions (``ControlProblem.model_action_encoding``)."""
    return problem_of(env).model_action_encoding(env.config)


def dlmdp_config(cfg: OpeRLConfig, env: DBSEnv, seed: int) -> Any:
    """The ``dbsope.ope.dlmdp.DLMDPConfig`` of the OPE step's refit (eq. 21)."""
    from dbsope.ope import dlmdp

    return dlmdp.DLMDPConfig(
        action=action_encoding(cfg, env),
        latent_dim=cfg.dlmdp_latent_dim,
        n_steps=cfg.dlmdp_steps,
        batch_size=cfg.dlmdp_batch_size,
        eval_every=cfg.dlmdp_eval_every,
        seed=seed,
    )


# ---------------------------------------------------------------------------------------------------- seeding


def _stream(seed: int, *key: int) -> np.random.SeedSequence:
    return np.random.SeedSequence(seed, spawn_key=(_ALG1, *key))


def _int_seed(ss: np.random.SeedSequence) -> int:
    return int(ss.generate_state(1, np.uint64)[0] >> np.uint64(1))


def visit_brain_seed(seed: int, visit: int) -> int:
    """The PD brain of visit ``visit`` (0-based) of run ``seed``, the same for both methods."""
    return _int_seed(_stream(seed, _VISIT_BRAIN, visit))


def first_deployed(seed: int, n_candidates: int) -> int:
    """π̃ at the first visit (Alg. 1: assigned at random), the same for both methods."""
    return int(np.random.default_rng(_stream(seed, _FIRST_CHOICE)).integers(n_candidates))


def random_choice(seed: int, selection: int, n_candidates: int) -> int:
    """The baseline's uniformly random π̃ for the visit after selection ``selection``."""
    return int(np.random.default_rng(_stream(seed, _CHOICE, selection)).integers(n_candidates))


def exploration_rng(seed: int, visit: int) -> np.random.Generator:
    """The deployed candidate's exploration stream at visit ``visit``, the same for both methods."""
    return np.random.default_rng(_stream(seed, _EXPLORE, visit))


def dlmdp_fit_seed(seed: int, selection: int) -> int:
    """The DL-MDP refit seed of OPE selection ``selection``."""
    return _int_seed(_stream(seed, _DLMDP_FIT, selection))


def dlmdp_rollout_seed(seed: int, selection: int) -> int:
    """The seed of the model rollouts of OPE selection ``selection``."""
    return _int_seed(_stream(seed, _DLMDP_ROLLOUT, selection))
