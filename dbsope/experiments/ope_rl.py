"""Algorithm 1 of Gao et al. (ICCPS 2022): OPE-enriched offline RL when the patient is rarely available
(§4.2, §5.2, Appendix E, Fig. 11; protocol docs/mdp.md §7).

Four candidate controllers Π = {π^(1), …, π^(4)} (the DQN α_q of §5.1.2, or the actor-critic pairs of §5.1.1 for
the variant the paper mentions at the end of §4.2) train for ``n_episodes`` (max_epi = 50) episodes of ``horizon``
(max_iter = 200) steps. The patient (the BGM) is available at episodes ``epi mod f_patient == 0`` (f_patient = 5):

- **visit** (Alg. 1 lines 5-15): the deployed candidate π̃ acts on a new PD brain (its behaviour form: ε-greedy,
  ε = 0.1, or the Gaussian-smoothed actor), learns online with its own update rule after every step (eq. 15 for the
  DQN, eqs. 10-11 for the actor-critic: ``agent.update()``, minibatches from B -- the "batch updates" extension the
  paper allows) and every tuple (s, u, r, s') joins the buffer B. Every candidate's replay buffer *is* B: each
  observes every visit tuple, only π̃ updates during the visit.
- **between visits** (lines 17-19): every candidate makes ``offline_updates_per_episode`` (max_iter) updates on B.
- **OPE** (lines 21-29), ``ope_lead_episodes`` (1) episode before each visit: the DL-MDP (``dbsope.ope.dlmdp``,
  eq. 21) is refitted from scratch on B, each candidate's target form interacts with it (eqs. 16-17) from the
  visits' initial states, and the candidate with the largest estimated return (eq. 5: Σ γ^j r_j, γ = 0.5, the
  model rollout truncated at T_gt where γ^T·max|r|/(1 − γ) ≤ 1e-4, mdp.md §6) becomes π̃.
- **baseline** (method ``"random"``): the same loop, π̃ drawn uniformly from Π at each visit instead.

Both methods of a seed share everything that is not the selection rule (common random numbers): the candidates'
initial weights (``training.new_agent`` streams), the first deployed candidate, the visit brains and the
exploration streams, so their curves can be compared seed by seed.

Regret of a selection (Fig. 11 companion): at every OPE episode all candidates' target forms also run on
``truth_episodes`` held-out BGM brains (the same brains every time, seed ``truth_seed``) for ``truth_steps`` = T_gt
steps; regret = J(best) − J(chosen) in the discounted return the selection estimates, next to the expected regret
of a uniform pick among the same candidates.

Caching (``dbsope.cache``): each (method, seed) run is one artifact of kind ``ope_rl_run`` (``run.npz``: the visit
episodes and per-selection estimates / truths; ``summary.json``: the records and the cost). Within a run the state
after each visit block (agents with optimisers and generators, B, records) is written atomically to
``<data_dir>/.resume/ope_rl_run/<key>/state.pt`` (``torch.load(weights_only=True)``) and removed once the artifact
is sealed, so an interrupted run resumes at its last finished visit with an identical result. The (method, seed)
runs are independent tasks: ``run_experiment(cfg, executor=dbsope.parallel.make_executor("dask", ...))`` maps
them over any ``dbsope.parallel`` executor::

    from dbsope.experiments import ope_rl
    cfg = ope_rl.experiment_config("paper")                 # 4 seeds × {ope, random}, 50 episodes × 200 steps
    runs = ope_rl.run_experiment(cfg)                      # {(method, seed): RunResult}, cached
    ope_rl.claim_check(runs, cfg.claim_from_episode)       # the paper's §5.2 claim, per visit and paired
"""

from __future__ import annotations

import dataclasses
import io
import math
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Sequence

import numpy as np
import torch

from dbsope import cache, paths, versions
from dbsope.agents import actor_critic, dqn
from dbsope.agents import training as tr
from dbsope.config import resolve, to_dict
from dbsope.data import Trajectories
from dbsope.envs.core import DBSEnv, PatternEnv, make_env, resolved_reward
from dbsope.envs.rewards import RewardConfig, qoc_reward
from dbsope.envs.rollout import rollout as bgm_rollout
from dbsope.io import atomic_write_bytes
from dbsope.ope import dlmdp
from dbsope.policy import project_scores

ARTIFACT_KIND = "ope_rl_run"
METHODS: tuple[str, ...] = ("ope", "random")
RESUME_DIR = ".resume"
"""Per-visit resume states live in ``<data_dir>/.resume/`` (not artifacts: removed when a run is sealed)."""
_RESUME_FORMAT = "dbsope.ope_rl.resume/1"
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

    def __post_init__(self) -> None:
        if self.n_episodes < 1 or self.horizon < 1:
            raise ValueError(f"n_episodes and horizon must be >= 1, got {self.n_episodes}, {self.horizon}")
        if self.f_patient < 2:
            raise ValueError(f"f_patient must be >= 2 (OPE runs between visits), got {self.f_patient}")
        if not 1 <= self.ope_lead_episodes < self.f_patient:
            raise ValueError(f"ope_lead_episodes must be in [1, f_patient - 1 = {self.f_patient - 1}], "
                             f"got {self.ope_lead_episodes}")
        if self.problem not in tr.PROBLEMS:
            raise ValueError(f"problem must be one of {list(tr.PROBLEMS)}, got {self.problem!r}")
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
        if not 1 <= self.dlmdp_chunk_steps <= self.horizon or self.horizon % self.dlmdp_chunk_steps:
            raise ValueError(f"dlmdp_chunk_steps must divide horizon={self.horizon}, got {self.dlmdp_chunk_steps}")
        for name in ("dlmdp_steps", "dlmdp_batch_size", "dlmdp_eval_every", "dlmdp_latent_dim", "truth_steps",
                     "warmup_windows"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("offline_updates_per_episode", "agent_batch_size", "agent_learning_starts", "ope_horizon"):
            v = getattr(self, name)
            if v is not None and v < (0 if name == "offline_updates_per_episode" else 1):
                raise ValueError(f"{name} must be None or >= {0 if name == 'offline_updates_per_episode' else 1}, "
                                 f"got {v}")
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
    "smoke": {"n_episodes": 6, "horizon": 6, "f_patient": 3, "seeds": (0, 1), "agent_batch_size": 4,
              "agent_learning_starts": 4, "dlmdp_steps": 60, "dlmdp_batch_size": 32, "dlmdp_eval_every": 30,
              "dlmdp_chunk_steps": 3, "ope_episodes": 4, "truth_episodes": 1, "truth_steps": 1,
              "claim_from_episode": 3},
    "paper": {"n_episodes": 50, "horizon": 200},
}  # fmt: skip


def experiment_config(profile: str = "smoke", **overrides: Any) -> OpeRLConfig:
    """The ``OpeRLConfig`` of a profile with optional per-field overrides (None: from the profile)."""
    return resolve(OpeRLConfig, PROFILES, profile, overrides=overrides)


def _training(cfg: OpeRLConfig) -> tr.TrainingConfig:
    return tr.TrainingConfig(n_episodes=cfg.n_episodes, horizon=cfg.horizon, simulator=cfg.simulator,
                             xi_beta_mv2=cfg.xi_beta_mv2, warmup_windows=cfg.warmup_windows)  # fmt: skip


def run_reward(cfg: OpeRLConfig, data_dir: str | Path | None) -> RewardConfig:
    """The reward the runs use, ξ_β resolved from the calibration in ``data_dir`` (the pipeline edge)."""
    return resolved_reward(tr.env_config(cfg.problem, _training(cfg)), data_dir)


def reward_in_force(cfg: OpeRLConfig, data_dir: str | Path | None) -> dict[str, Any]:
    """The reward thresholds and levels the runs use (ξ_β resolved from the calibration), for figure sidecars."""
    return dataclasses.asdict(run_reward(cfg, data_dir))


def _env(cfg: OpeRLConfig, reward: RewardConfig | None, horizon: int | None = None,
         n_threads: int | None = None) -> DBSEnv:
    env_cfg = tr.env_config(cfg.problem, _training(cfg), n_threads)
    return make_env(dataclasses.replace(env_cfg, horizon=horizon or cfg.horizon), reward)


def candidate_config(cfg: OpeRLConfig, name: str) -> dqn.DQNConfig | actor_critic.ActorCriticConfig:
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
    module = dqn if cfg.problem == "frequency" else actor_critic
    env_gamma = tr.env_config(cfg.problem, _training(cfg)).gamma
    agents: list[tr.Agent] = []
    for name in cfg.candidate_names:
        agent_cfg = candidate_config(cfg, name)
        tr.check_gamma(agent_cfg, env_gamma, name)
        ss = np.random.SeedSequence(seed, spawn_key=(tr._TORCH, tr.controller_tag(name)))
        agents.append(module.make_agent(agent_cfg, state_scale, ss))
    return agents


def action_encoding(cfg: OpeRLConfig, env: DBSEnv) -> dlmdp.ActionEncoding:
    if isinstance(env, PatternEnv):
        return dlmdp.ActionEncoding.top_k(env.config.n_pulses, env.config.n_slots)
    return dlmdp.ActionEncoding.one_hot(env.n_actions)  # type: ignore[attr-defined]


def dlmdp_config(cfg: OpeRLConfig, env: DBSEnv, seed: int) -> dlmdp.DLMDPConfig:
    return dlmdp.DLMDPConfig(action=action_encoding(cfg, env), latent_dim=cfg.dlmdp_latent_dim,
                             n_steps=cfg.dlmdp_steps, batch_size=cfg.dlmdp_batch_size,
                             eval_every=cfg.dlmdp_eval_every, seed=seed)  # fmt: skip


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


# ---------------------------------------------------------------------------------------------------- one run


@dataclass
class RunResult:
    """One (method, seed) run of Algorithm 1.

    Visit arrays (K visits): ``visit_episode``, ``deployed`` (candidate index), ``return_undiscounted`` (Σ_j r_j of
    the deployed policy, Fig. 11), ``return_discounted``, ``frac_r_a``, ``pulse_hz_mean``, ``e_bar_mean``,
    ``beta_bar_mean_mv2``; the episodes themselves: ``states`` (K, T+1, 2, l), ``actions``, ``rewards``,
    ``behavior_logp``, ``brain_seeds``. Selection arrays (S selections, one per OPE episode): ``selection_episode``,
    ``chosen``, ``estimate`` / ``estimate_stderr`` (S, n_candidates; NaN for the baseline), ``truth`` (S,
    n_candidates; NaN where not evaluated), ``regret``, ``regret_uniform``, ``rank_corr``.
    """

    method: str
    seed: int
    candidates: tuple[str, ...]
    arrays: dict[str, np.ndarray]
    cost: dict[str, float]
    key: str = ""

    def __getitem__(self, name: str) -> np.ndarray:
        return self.arrays[name]


@dataclass
class _State:
    agents: list[tr.Agent]
    deployed_next: int
    visits: list[dict[str, np.ndarray]] = field(default_factory=list)
    selections: list[dict[str, Any]] = field(default_factory=list)
    cost: dict[str, float] = field(default_factory=dict)


COST_FIELDS: tuple[str, ...] = (
    "bgm_brain_s_visits", "bgm_brain_s_truth", "dlmdp_model_brain_s", "dlmdp_fit_steps", "agent_updates",
    "wall_visit_env_s", "wall_visit_agent_s", "wall_offline_s", "wall_dlmdp_fit_s", "wall_dlmdp_rollout_s",
    "wall_truth_s", "wall_total_s",
)  # fmt: skip
"""Cost counters of a run: simulated brain-seconds on the BGM (visits incl. warm-up; held-out truth) and in the
DL-MDP (model steps × T_w), DL-MDP gradient steps, agent updates, and wall seconds per stage."""


def run_algorithm1(cfg: OpeRLConfig, method: str, seed: int, *, reward: RewardConfig | None = None,
                   resume_dir: str | Path | None = None, n_threads: int | None = 1, torch_threads: int | None = 1,
                   progress: bool = False) -> RunResult:
    """Algorithm 1 (Appendix E) for one ``method`` ("ope" or "random") and ``seed``; a pure function of its
    arguments (``reward``: the reward in force, ``run_reward(cfg, data_dir)``; None only when ``cfg.xi_beta_mv2``
    is set; ``resume_dir``: where to keep and find the per-visit resume state; None: no resuming).

    ``n_threads``: the simulator kernel's threads (one brain per visit: 1); ``torch_threads``: torch's intra-op
    threads during the run, restored afterwards (the networks are small: 1; None leaves torch's setting). Run
    several (method, seed) tasks side by side (``run_experiment(executor=...)``) to use more cores.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {list(METHODS)}, got {method!r}")
    before = torch.get_num_threads()
    if torch_threads is not None:
        torch.set_num_threads(torch_threads)
    try:
        return _run(cfg, method, seed, reward, resume_dir, n_threads, progress)
    finally:
        torch.set_num_threads(before)


def _run(cfg: OpeRLConfig, method: str, seed: int, reward: RewardConfig | None, resume_dir: str | Path | None,
         n_threads: int | None, progress: bool) -> RunResult:
    t_start = time.perf_counter()
    env = _env(cfg, reward, n_threads=n_threads)
    scale = tr.state_scale_of(env.reward_config)
    names = cfg.candidate_names
    visits, selections = cfg.visit_episodes, cfg.selection_episodes
    state = _State(new_candidates(cfg, seed, scale), first_deployed(seed, len(names)),
                   cost={k: 0.0 for k in COST_FIELDS})  # fmt: skip
    resume = Path(resume_dir) / "state.pt" if resume_dir is not None else None
    if resume is not None and resume.is_file():
        _load_resume(resume, state)
    wall_before = state.cost["wall_total_s"]
    blocks: Any = range(len(state.visits), len(visits))
    if progress:
        from dbsope.config import progress as bar

        blocks = bar(blocks, desc=f"Alg. 1 {method} seed {seed}", unit="visit", initial=len(state.visits),
                     total=len(visits))  # fmt: skip
    truth_env = _env(cfg, reward, horizon=cfg.truth_steps, n_threads=n_threads) if cfg.truth_episodes else None
    for k in blocks:
        deployed = state.deployed_next
        state.visits.append(_visit(cfg, env, state, deployed, seed, k))
        end = visits[k + 1] if k + 1 < len(visits) else cfg.n_episodes
        for epi in range(visits[k] + 1, end):
            _offline_episode(cfg, state)
            if epi in selections:
                sel = _select(cfg, env, truth_env, state, method, seed, len(state.selections), epi)
                state.selections.append(sel)
                state.deployed_next = int(sel["chosen"])
        state.cost["wall_total_s"] = wall_before + time.perf_counter() - t_start
        if resume is not None:
            _save_resume(resume, state)
    state.cost["wall_total_s"] = wall_before + time.perf_counter() - t_start
    return RunResult(method, seed, names, _result_arrays(cfg, env, state), dict(state.cost))


def _visit(cfg: OpeRLConfig, env: DBSEnv, state: _State, d: int, seed: int, k: int) -> dict[str, np.ndarray]:
    """Alg. 1 lines 5-15: the deployed candidate ``d`` on a new PD brain, learning online; tuples join B."""
    agents, T = state.agents, cfg.horizon
    brain = visit_brain_seed(seed, k)
    rng = np.random.default_rng(_stream(seed, _EXPLORE, k))
    t0 = time.perf_counter()
    s = env.reset([brain])
    env_s, agent_s = time.perf_counter() - t0, 0.0
    states = np.zeros((T + 1, *s.shape[1:]), dtype=np.float32)
    rewards, logp, e_bar, beta_bar = (np.zeros(T) for _ in range(4))
    n_pulses = np.zeros(T, dtype=np.int64)
    actions: list[np.ndarray] = []
    states[0] = s[0]
    for t in range(T):
        t0 = time.perf_counter()
        a, lp = agents[d].act(s, rng)
        executed = project_scores(a, env.config.n_pulses) if isinstance(env, PatternEnv) else a
        t1 = time.perf_counter()
        res = env.step(executed)
        t2 = time.perf_counter()
        for agent in agents:
            agent.observe(s, a, res.rewards, res.states)
        for _ in range(agents[d].cfg.updates_per_step):
            if agents[d].update() is not None:
                state.cost["agent_updates"] += 1
        agent_s += (t1 - t0) + (time.perf_counter() - t2)
        env_s += t2 - t1
        s = res.states
        states[t + 1], rewards[t], logp[t] = s[0], res.rewards[0], lp[0]
        e_bar[t], beta_bar[t], n_pulses[t] = res.info["e_bar"][0], res.info["beta_bar"][0], res.info["n_pulses"][0]
        actions.append(np.asarray(a)[0])
    window_s = env.config.window_ms / 1000.0
    state.cost["bgm_brain_s_visits"] += (T + env.config.warmup_windows) * window_s
    state.cost["wall_visit_env_s"] += env_s
    state.cost["wall_visit_agent_s"] += agent_s
    return {"states": states, "actions": np.stack(actions), "rewards": rewards, "behavior_logp": logp,
            "e_bar": e_bar, "beta_bar_mv2": beta_bar, "n_pulses": n_pulses, "brain_seed": np.int64(brain),
            "deployed": np.int64(d)}  # fmt: skip


def _offline_episode(cfg: OpeRLConfig, state: _State) -> None:
    """Alg. 1 lines 17-19: every candidate updates on B (its replay buffer holds exactly B)."""
    t0 = time.perf_counter()
    for agent in state.agents:
        n = cfg.horizon * agent.cfg.updates_per_step if cfg.offline_updates_per_episode is None \
            else cfg.offline_updates_per_episode
        for _ in range(n):
            if agent.update() is not None:
                state.cost["agent_updates"] += 1
    state.cost["wall_offline_s"] += time.perf_counter() - t0


def buffer_trajectories(visits: Sequence[dict[str, np.ndarray]], chunk_steps: int, gamma: float,
                        kind: str, n_pulses: int = 0) -> Trajectories:
    """B as ``Trajectories`` for the DL-MDP: each visit episode cut into pseudo-episodes of ``chunk_steps``
    (same transitions; the held-out split is over chunks). ``policy_ids``: the deployed candidate."""
    parts = []
    for v in visits:
        T = len(v["rewards"])
        n = T // chunk_steps
        s = v["states"]
        a = v["actions"]
        env_actions = None
        if kind == "scores":
            env_actions = project_scores(a, n_pulses).reshape(n, chunk_steps, -1)
        parts.append(Trajectories(
            states=s[:-1].reshape(n, chunk_steps, *s.shape[1:]), actions=a.reshape(n, chunk_steps, *a.shape[1:]),
            rewards=v["rewards"].reshape(n, chunk_steps), next_states=s[1:].reshape(n, chunk_steps, *s.shape[1:]),
            behavior_logp=v["behavior_logp"].reshape(n, chunk_steps),
            policy_ids=np.full(n, int(v["deployed"]), dtype=np.int64),
            seeds=np.full(n, int(v["brain_seed"]), dtype=np.int64), gamma=gamma, kind=kind,  # type: ignore[arg-type]
            env_actions=env_actions))  # fmt: skip
    return Trajectories.concatenate(parts)


def _select(cfg: OpeRLConfig, env: DBSEnv, truth_env: DBSEnv | None, state: _State, method: str, seed: int,
            i: int, episode: int) -> dict[str, Any]:
    """Alg. 1 lines 21-29 (method "ope") or the baseline's uniform pick; optionally the held-out truth."""
    n = len(state.agents)
    estimate = np.full(n, np.nan)
    stderr = np.full(n, np.nan)
    best_step = -1
    window_s = env.config.window_ms / 1000.0
    if method == "ope":
        traj = buffer_trajectories(state.visits, cfg.dlmdp_chunk_steps, env.config.gamma, env.kind,
                                   getattr(env.config, "n_pulses", 0))  # fmt: skip
        t0 = time.perf_counter()
        fit = dlmdp.fit_dlmdp(traj, dlmdp_config(cfg, env, _int_seed(_stream(seed, _DLMDP_FIT, i))), progress=False)
        t1 = time.perf_counter()
        s0 = np.stack([v["states"][0] for v in state.visits])
        ro_cfg = dlmdp.RolloutConfig(n_episodes=cfg.ope_episodes, horizon=cfg.ope_horizon,
                                     seed=_int_seed(_stream(seed, _DLMDP_ROLLOUT, i)))  # fmt: skip
        ro = dlmdp.rollout(fit.model, [a.policy("target") for a in state.agents], s0, env.config.gamma, ro_cfg)
        returns = ro.returns
        estimate, stderr = returns.mean(axis=1), returns.std(axis=1, ddof=1) / math.sqrt(returns.shape[1])
        chosen = int(np.argmax(estimate))
        best_step = fit.best_step
        state.cost["wall_dlmdp_fit_s"] += t1 - t0
        state.cost["wall_dlmdp_rollout_s"] += time.perf_counter() - t1
        state.cost["dlmdp_fit_steps"] += cfg.dlmdp_steps
        state.cost["dlmdp_model_brain_s"] += ro.rewards.size * window_s
    else:
        chosen = random_choice(seed, i, n)
    truth = np.full(n, np.nan)
    if truth_env is not None and (method == "ope" or cfg.truth_for_random):
        truth = _truth(cfg, truth_env, state)
    best = np.nanmax(truth) if np.isfinite(truth).all() else np.nan
    return {"episode": episode, "chosen": chosen, "estimate": estimate, "estimate_stderr": stderr, "truth": truth,
            "regret": float(best - truth[chosen]), "regret_uniform": float(best - truth.mean()),
            "rank_corr": rank_correlation(estimate, truth), "dlmdp_best_step": best_step}  # fmt: skip


def _truth(cfg: OpeRLConfig, truth_env: DBSEnv, state: _State) -> np.ndarray:
    """Each candidate's discounted return (target form) on the held-out brains, T_gt steps (mdp.md §6)."""
    t0 = time.perf_counter()
    out = np.array([bgm_rollout(truth_env, a.policy("target"), cfg.truth_episodes, seed=cfg.truth_seed,
                                batch_size=cfg.truth_episodes, n_steps=cfg.truth_steps).episode_returns().mean()
                    for a in state.agents])  # fmt: skip
    window_s = truth_env.config.window_ms / 1000.0
    state.cost["bgm_brain_s_truth"] += (len(state.agents) * cfg.truth_episodes
                                        * (cfg.truth_steps + truth_env.config.warmup_windows) * window_s)
    state.cost["wall_truth_s"] += time.perf_counter() - t0
    return out


def rank_correlation(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's ρ of two score vectors (average ranks for ties); NaN if either is constant or not finite."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if not (np.isfinite(x).all() and np.isfinite(y).all()) or np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan")
    from scipy.stats import rankdata

    rx, ry = rankdata(x), rankdata(y)
    return float(np.corrcoef(rx, ry)[0, 1])


def _result_arrays(cfg: OpeRLConfig, env: DBSEnv, state: _State) -> dict[str, np.ndarray]:
    v = state.visits
    rewards = np.stack([x["rewards"] for x in v])
    env_cfg = env.config
    gamma = env_cfg.gamma
    e_bar, beta_bar = np.stack([x["e_bar"] for x in v]), np.stack([x["beta_bar_mv2"] for x in v])
    out: dict[str, np.ndarray] = {
        "visit_episode": np.asarray(cfg.visit_episodes[: len(v)], dtype=np.int64),
        "deployed": np.array([int(x["deployed"]) for x in v], dtype=np.int64),
        "return_undiscounted": rewards.sum(axis=1),
        "return_discounted": rewards @ (gamma ** np.arange(rewards.shape[1])),
        "pulse_hz_mean": np.stack([x["n_pulses"] for x in v]).mean(axis=1) / (env_cfg.window_ms / 1000.0),
        "e_bar_mean": e_bar.mean(axis=1), "beta_bar_mean_mv2": beta_bar.mean(axis=1),
        "frac_r_a": np.mean(qoc_reward(e_bar, beta_bar, env.reward_config) == env.reward_config.r_a, axis=1),
        "states": np.stack([x["states"] for x in v]),
        "actions": np.stack([x["actions"] for x in v]), "rewards": rewards,
        "behavior_logp": np.stack([x["behavior_logp"] for x in v]), "e_bar": e_bar, "beta_bar_mv2": beta_bar,
        "n_pulses": np.stack([x["n_pulses"] for x in v]),
        "brain_seeds": np.array([int(x["brain_seed"]) for x in v], dtype=np.int64),
    }  # fmt: skip
    sel = state.selections
    n = len(state.agents)
    out.update({
        "selection_episode": np.array([s["episode"] for s in sel], dtype=np.int64),
        "chosen": np.array([s["chosen"] for s in sel], dtype=np.int64),
        "estimate": np.array([s["estimate"] for s in sel], dtype=np.float64).reshape(-1, n),
        "estimate_stderr": np.array([s["estimate_stderr"] for s in sel], dtype=np.float64).reshape(-1, n),
        "truth": np.array([s["truth"] for s in sel], dtype=np.float64).reshape(-1, n),
        "regret": np.array([s["regret"] for s in sel], dtype=np.float64),
        "regret_uniform": np.array([s["regret_uniform"] for s in sel], dtype=np.float64),
        "rank_corr": np.array([s["rank_corr"] for s in sel], dtype=np.float64),
        "dlmdp_best_step": np.array([s["dlmdp_best_step"] for s in sel], dtype=np.int64),
    })  # fmt: skip
    return out


# ---------------------------------------------------------------------------------------------------- resume


def _save_resume(path: Path, state: _State) -> None:
    payload = {
        "format": _RESUME_FORMAT,
        "agents": [a.state_dict() for a in state.agents],
        "deployed_next": int(state.deployed_next),
        "visits": [{k: torch.as_tensor(np.asarray(v)) for k, v in x.items()} for x in state.visits],
        "selections": [{k: (torch.as_tensor(v) if isinstance(v, np.ndarray) else v) for k, v in s.items()}
                       for s in state.selections],
        "cost": dict(state.cost),
    }  # fmt: skip
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(path, buf.getvalue())


def _load_resume(path: Path, state: _State) -> None:
    payload = torch.load(path, map_location="cpu", weights_only=True)
    if payload.get("format") != _RESUME_FORMAT or len(payload["agents"]) != len(state.agents):
        raise ValueError(f"{path} is not an Algorithm-1 resume state for {len(state.agents)} candidates; delete it")
    for agent, sd in zip(state.agents, payload["agents"]):
        agent.load_state_dict(sd)
    state.visits = [{k: v.numpy() for k, v in x.items()} for x in payload["visits"]]
    for v in state.visits:
        for agent in state.agents:  # every candidate's replay buffer is B, in the order the tuples came
            agent.observe(v["states"][:-1], v["actions"], v["rewards"], v["states"][1:])
    state.selections = [{k: (v.numpy() if isinstance(v, torch.Tensor) else v) for k, v in s.items()}
                        for s in payload["selections"]]
    state.deployed_next = int(payload["deployed_next"])
    state.cost = {k: float(payload["cost"].get(k, 0.0)) for k in COST_FIELDS}


# ---------------------------------------------------------------------------------------------------- cache


ALGORITHM_VERSION = versions.ALGORITHM1
"""Version of the Algorithm 1 loop in the run keys (``dbsope.versions.ALGORITHM1``): bumped when an edit changes what
a run computes."""


def code_version(cfg: OpeRLConfig) -> str:
    """``dbsope.versions.algorithm1``: the simulator version + ``ALGORITHM_VERSION``. The candidates' agent
    configs and the environment are in the key itself; edits of the agent or DL-MDP code do not invalidate runs
    (as for ``rl_checkpoint``) -- pass ``fresh=True`` after such a change."""
    return versions.algorithm1(cfg.simulator)


def run_key_config(cfg: OpeRLConfig, method: str, seed: int, data_dir: str | Path | None) -> dict[str, Any]:
    """The cache-key config of one (method, seed) run: every setting but the other seeds and methods, the
    candidates' resolved agent configs and the environment in force (ξ_β resolved in ``data_dir``)."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {list(METHODS)}, got {method!r}")
    env_cfg = tr.env_config(cfg.problem, _training(cfg))
    keyed_env = dataclasses.replace(env_cfg, n_threads=None, reward=resolved_reward(env_cfg, data_dir))
    settings = {k: v for k, v in to_dict(cfg).items() if k not in ("seeds", "methods", "claim_from_episode")}
    if method == "random":  # the DL-MDP settings do not change a baseline run
        settings = {k: v for k, v in settings.items() if not k.startswith(("dlmdp_", "ope_episodes", "ope_horizon"))}
        if not cfg.truth_for_random:
            settings = {k: v for k, v in settings.items() if not k.startswith("truth_")}
    return {"method": method, "seed": int(seed), "settings": settings, "candidates": list(cfg.candidate_names),
            "agents": {n: to_dict(candidate_config(cfg, n)) for n in cfg.candidate_names},
            "env": to_dict(keyed_env), "env_class": type(env_cfg).__name__}  # fmt: skip


@dataclass(frozen=True)
class RunTask:
    """One (method, seed) run as an independent, picklable task for ``dbsope.parallel`` executors."""

    cfg: OpeRLConfig
    method: str
    seed: int
    data_dir: str
    fresh: bool = False
    n_threads: int | None = 1
    torch_threads: int | None = 1
    progress: bool = False


def run_task(task: RunTask) -> str:
    """Load or compute (and store) one run's ``ope_rl_run`` artifact; returns its key (top-level: picklable)."""
    store = cache.Cache(task.data_dir)
    key_cfg = run_key_config(task.cfg, task.method, task.seed, task.data_dir)
    reward = run_reward(task.cfg, task.data_dir)
    version = code_version(task.cfg)
    resume_dir = store.root / RESUME_DIR / ARTIFACT_KIND / store.key(ARTIFACT_KIND, key_cfg, version)
    if task.fresh and resume_dir.exists():
        shutil.rmtree(resume_dir)

    def compute(out: Path) -> dict[str, Any]:
        res = run_algorithm1(task.cfg, task.method, task.seed, reward=reward, resume_dir=resume_dir,
                             n_threads=task.n_threads, torch_threads=task.torch_threads,
                             progress=task.progress)  # fmt: skip
        cache.save_arrays(out / "run.npz", res.arrays)
        cache.save_json(out / "summary.json", _summary(task.cfg, res))
        return {k: res.cost[k] for k in ("bgm_brain_s_visits", "bgm_brain_s_truth", "dlmdp_model_brain_s",
                                         "wall_total_s")}

    art = store.get_or_compute(ARTIFACT_KIND, key_cfg, compute, fresh=task.fresh, code_version=version)
    if resume_dir.exists():
        shutil.rmtree(resume_dir, ignore_errors=True)
    return art.key


def _summary(cfg: OpeRLConfig, res: RunResult) -> dict[str, Any]:
    a = res.arrays
    per_visit = {k: a[k].tolist() for k in ("visit_episode", "deployed", "return_undiscounted", "return_discounted",
                                            "pulse_hz_mean", "e_bar_mean", "beta_bar_mean_mv2")}
    per_selection = {k: _finite(a[k].tolist()) for k in ("selection_episode", "chosen", "estimate",
                                                         "estimate_stderr", "truth", "regret", "regret_uniform",
                                                         "rank_corr", "dlmdp_best_step")}
    return {"method": res.method, "seed": res.seed, "candidates": list(res.candidates), "config": to_dict(cfg),
            "per_visit": per_visit, "per_selection": per_selection, "cost": res.cost,
            "units": {"returns": "raw sums of rewards (eq. 13); discounted: gamma 0.5", "pulse_hz_mean": "Hz",
                      "brain_s": "simulated seconds (model steps x T_w for the DL-MDP)", "wall": "s"}}  # fmt: skip


def _finite(x: Any) -> Any:
    if isinstance(x, list):
        return [_finite(v) for v in x]
    return None if isinstance(x, float) and not math.isfinite(x) else x


def load_run(art: cache.Artifact) -> RunResult:
    """A stored run as a ``RunResult`` (arrays verified against the artifact's sha256)."""
    summary = art.json("summary.json")
    return RunResult(summary["method"], int(summary["seed"]), tuple(summary["candidates"]), art.arrays("run.npz"),
                     {k: float(v) for k, v in summary["cost"].items()}, art.key)  # fmt: skip


def run_experiment(cfg: OpeRLConfig, *, data_dir: str | Path | None = None, executor: Any = None,
                   fresh: bool = False, n_threads: int | None = 1, torch_threads: int | None = 1,
                   progress: bool = False) -> dict[tuple[str, int], RunResult]:
    """Every (method, seed) run of ``cfg``, loaded from the cache or computed and stored.

    ``executor``: a ``dbsope.parallel`` executor to map the missing runs over (in-process when None). Under
    ``DBSOPE_CACHED_ONLY=1`` a missing run raises ``dbsope.cache.ArtifactMissing``.
    """
    root = str(paths.data_dir(data_dir))
    tasks = [RunTask(cfg, m, s, root, fresh, n_threads, torch_threads, progress) for m in cfg.methods
             for s in cfg.seeds]
    if executor is None:
        keys = [run_task(t) for t in tasks]
    else:
        cost = [planned_cost(cfg, t.method)["bgm_brain_s"] for t in tasks]
        keys = executor.map(run_task, tasks, desc="Alg. 1 runs", cost=cost, unit="brain-s")
    store = cache.Cache(root)
    return {(t.method, t.seed): load_run(store.load_key(ARTIFACT_KIND, k)) for t, k in zip(tasks, keys)}


def planned_cost(cfg: OpeRLConfig, method: str) -> dict[str, float]:
    """What one run will simulate: BGM brain-seconds (visits + held-out truth) and DL-MDP gradient steps."""
    window_s = tr.env_config(cfg.problem, _training(cfg)).window_ms / 1000.0
    visits = len(cfg.visit_episodes) * (cfg.horizon + cfg.warmup_windows) * window_s
    n_sel, n_c = len(cfg.selection_episodes), len(cfg.candidate_names)
    truth = 0.0
    if cfg.truth_episodes and (method == "ope" or cfg.truth_for_random):
        truth = n_sel * n_c * cfg.truth_episodes * (cfg.truth_steps + cfg.warmup_windows) * window_s
    steps = n_sel * cfg.dlmdp_steps if method == "ope" else 0
    return {"bgm_brain_s_visits": visits, "bgm_brain_s_truth": truth, "bgm_brain_s": visits + truth,
            "dlmdp_fit_steps": float(steps)}


# ---------------------------------------------------------------------------------------------------- analysis


def curves(runs: dict[tuple[str, int], RunResult], value: str = "return_undiscounted") -> dict[str, dict[str, Any]]:
    """Per method: visit episodes, the per-seed values (n_seeds, K), their mean and std over seeds (Fig. 11)."""
    out: dict[str, dict[str, Any]] = {}
    for method in METHODS:
        mine = sorted((s, r) for (m, s), r in runs.items() if m == method)
        if not mine:
            continue
        vals = np.stack([r[value] for _, r in mine])
        out[method] = {"episode": mine[0][1]["visit_episode"], "seeds": [s for s, _ in mine], "values": vals,
                       "mean": vals.mean(axis=0), "std": vals.std(axis=0)}  # fmt: skip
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
        "from_episode": from_episode, "seeds": seeds, "visit_episode": ep[late].tolist(),
        "ope_mean": vo[:, late].mean(axis=0).tolist(), "random_mean": vr[:, late].mean(axis=0).tolist(),
        "diff_per_seed": diff.tolist(), "diff_mean": diff.mean(axis=0).tolist(),
        "above_at_every_visit": bool(np.all(vo[:, late].mean(axis=0) > vr[:, late].mean(axis=0))),
        "visits_above": int(np.sum(vo[:, late].mean(axis=0) > vr[:, late].mean(axis=0))), "n_visits": int(late.sum()),
        "per_seed_mean_diff": per_seed.tolist(), "seeds_positive": int(np.sum(per_seed > 0)),
        "paired_mean_diff": float(per_seed.mean()), "paired_std_diff": float(per_seed.std(ddof=1)) if len(seeds) > 1
        else float("nan"), "paired_t": t_stat, "paired_p_two_sided": p_value,
        "ope_above_best_random_mean": bool(np.all(vo[:, late].mean(axis=0) > vr.mean(axis=0).max())),
    }  # fmt: skip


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
        out[method] = {"episode": mine[0][1]["selection_episode"], "seeds": [s for s, _ in mine], "regret": reg,
                       "regret_uniform": uni, "rank_corr": rho, "regret_mean": reg.mean(axis=0),
                       "regret_std": reg.std(axis=0), "regret_uniform_mean": uni.mean(axis=0),
                       "regret_uniform_std": uni.std(axis=0), "chosen_best_fraction": float(np.mean(reg <= 0.0))}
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
