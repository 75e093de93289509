"""One run of Algorithm 1 (paper §4.2, Appendix E; mdp.md §7) for a method ("ope" or "random") and a seed:
patient visits (the shared step loop, ``dbsope.envs.step_loop``), offline updates on the buffer B, the DL-MDP OPE
selection and the held-out truth behind the regret.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dbsope.agents import training as tr
from dbsope.data import Trajectories
from dbsope.envs.core import DBSEnv
from dbsope.envs.rewards import RewardConfig, qoc_reward
from dbsope.envs.rollout import rollout as bgm_rollout
from dbsope.envs.step_loop import run_episodes
from dbsope.experiments.ope_rl_config import (
    METHODS,
    OpeRLConfig,
    dlmdp_config,
    dlmdp_fit_seed,
    dlmdp_rollout_seed,
    exploration_rng,
    first_deployed,
    new_candidates,
    random_choice,
    run_env,
    visit_brain_seed,
)
from dbsope.experiments.ope_rl_state import COST_FIELDS, RunResult, RunState, load_resume, save_resume
from dbsope.ope import dlmdp
from dbsope.policy import project_scores


def run_algorithm1(
    cfg: OpeRLConfig,
    method: str,
    seed: int,
    *,
    reward: RewardConfig | None = None,
    resume_dir: str | Path | None = None,
    n_threads: int | None = 1,
    torch_threads: int | None = 1,
    progress: bool = False,
) -> RunResult:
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


def _run(
    cfg: OpeRLConfig,
    method: str,
    seed: int,
    reward: RewardConfig | None,
    resume_dir: str | Path | None,
    n_threads: int | None,
    progress: bool,
) -> RunResult:
    t_start = time.perf_counter()
    env = run_env(cfg, reward, n_threads=n_threads)
    scale = tr.state_scale_of(env.reward_config)
    names = cfg.candidate_names
    visits, selections = cfg.visit_episodes, cfg.selection_episodes
    state = RunState(
        new_candidates(cfg, seed, scale), first_deployed(seed, len(names)), cost={k: 0.0 for k in COST_FIELDS}
    )
    resume = Path(resume_dir) / "state.pt" if resume_dir is not None else None
    if resume is not None and resume.is_file():
        load_resume(resume, state)
    wall_before = state.cost["wall_total_s"]
    blocks: Any = range(len(state.visits), len(visits))
    if progress:
        from dbsope.config import progress as bar

        blocks = bar(
            blocks, desc=f"Alg. 1 {method} seed {seed}", unit="visit", initial=len(state.visits), total=len(visits)
        )
    truth_env = run_env(cfg, reward, horizon=cfg.truth_steps, n_threads=n_threads) if cfg.truth_episodes else None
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
            save_resume(resume, state)
    state.cost["wall_total_s"] = wall_before + time.perf_counter() - t_start
    return RunResult(method, seed, names, _result_arrays(cfg, env, state), dict(state.cost))


def _visit(cfg: OpeRLConfig, env: DBSEnv, state: RunState, d: int, seed: int, k: int) -> dict[str, np.ndarray]:
    """Alg. 1 lines 5-15: the deployed candidate ``d`` on a new PD brain, learning online; tuples join B."""
    agents = state.agents
    brain = visit_brain_seed(seed, k)
    rng = exploration_rng(seed, k)

    def learn(s: np.ndarray, a: np.ndarray, res: Any) -> None:
        for agent in agents:
            agent.observe(s, a, res.rewards, res.states)
        for _ in range(agents[d].cfg.updates_per_step):
            if agents[d].update() is not None:
                state.cost["agent_updates"] += 1

    rec = run_episodes(env, [brain], lambda s: agents[d].act(s, rng), cfg.horizon, learn)
    window_s = env.config.window_ms / 1000.0
    state.cost["bgm_brain_s_visits"] += (cfg.horizon + env.config.warmup_windows) * window_s
    state.cost["wall_visit_env_s"] += rec.env_s
    state.cost["wall_visit_agent_s"] += rec.agent_s
    states = np.concatenate([rec.states[0, :1], rec.next_states[0]])
    return {
        "states": states,
        "actions": rec.actions[0],
        "rewards": rec.rewards[0],
        "behavior_logp": rec.behavior_logp[0],
        "e_bar": rec.e_bar[0],
        "beta_bar_mv2": rec.beta_bar_mv2[0],
        "n_pulses": rec.n_pulses[0],
        "brain_seed": np.int64(brain),
        "deployed": np.int64(d),
    }


def _offline_episode(cfg: OpeRLConfig, state: RunState) -> None:
    """Alg. 1 lines 17-19: every candidate updates on B (its replay buffer holds exactly B)."""
    t0 = time.perf_counter()
    for agent in state.agents:
        n = (
            cfg.horizon * agent.cfg.updates_per_step
            if cfg.offline_updates_per_episode is None
            else cfg.offline_updates_per_episode
        )
        for _ in range(n):
            if agent.update() is not None:
                state.cost["agent_updates"] += 1
    state.cost["wall_offline_s"] += time.perf_counter() - t0


def buffer_trajectories(
    visits: Sequence[dict[str, np.ndarray]], chunk_steps: int, gamma: float, kind: str, n_pulses: int = 0
) -> Trajectories:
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
        parts.append(
            Trajectories(
                states=s[:-1].reshape(n, chunk_steps, *s.shape[1:]),
                actions=a.reshape(n, chunk_steps, *a.shape[1:]),
                rewards=v["rewards"].reshape(n, chunk_steps),
                next_states=s[1:].reshape(n, chunk_steps, *s.shape[1:]),
                behavior_logp=v["behavior_logp"].reshape(n, chunk_steps),
                policy_ids=np.full(n, int(v["deployed"]), dtype=np.int64),
                seeds=np.full(n, int(v["brain_seed"]), dtype=np.int64),
                gamma=gamma,
                kind=kind,  # type: ignore[arg-type]
                env_actions=env_actions,
            )
        )
    return Trajectories.concatenate(parts)


def _select(
    cfg: OpeRLConfig,
    env: DBSEnv,
    truth_env: DBSEnv | None,
    state: RunState,
    method: str,
    seed: int,
    i: int,
    episode: int,
) -> dict[str, Any]:
    """Alg. 1 lines 21-29 (method "ope") or the baseline's uniform pick; optionally the held-out truth."""
    n = len(state.agents)
    estimate = np.full(n, np.nan)
    stderr = np.full(n, np.nan)
    best_step = -1
    window_s = env.config.window_ms / 1000.0
    if method == "ope":
        traj = buffer_trajectories(
            state.visits, cfg.dlmdp_chunk_steps, env.config.gamma, env.kind, getattr(env.config, "n_pulses", 0)
        )
        t0 = time.perf_counter()
        fit = dlmdp.fit_dlmdp(traj, dlmdp_config(cfg, env, dlmdp_fit_seed(seed, i)), progress=False)
        t1 = time.perf_counter()
        s0 = np.stack([v["states"][0] for v in state.visits])
        ro_cfg = dlmdp.RolloutConfig(
            n_episodes=cfg.ope_episodes, horizon=cfg.ope_horizon, seed=dlmdp_rollout_seed(seed, i)
        )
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
    return {
        "episode": episode,
        "chosen": chosen,
        "estimate": estimate,
        "estimate_stderr": stderr,
        "truth": truth,
        "regret": float(best - truth[chosen]),
        "regret_uniform": float(best - truth.mean()),
        "rank_corr": rank_correlation(estimate, truth),
        "dlmdp_best_step": best_step,
    }


def _truth(cfg: OpeRLConfig, truth_env: DBSEnv, state: RunState) -> np.ndarray:
    """Each candidate's discounted return (target form) on the held-out brains, T_gt steps (mdp.md §6)."""
    t0 = time.perf_counter()
    out = np.array(
        [
            bgm_rollout(
                truth_env,
                a.policy("target"),
                cfg.truth_episodes,
                seed=cfg.truth_seed,
                batch_size=cfg.truth_episodes,
                n_steps=cfg.truth_steps,
            )
            .episode_returns()
            .mean()
            for a in state.agents
        ]
    )
    window_s = truth_env.config.window_ms / 1000.0
    state.cost["bgm_brain_s_truth"] += (
        len(state.agents) * cfg.truth_episodes * (cfg.truth_steps + truth_env.config.warmup_windows) * window_s
    )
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


def _result_arrays(cfg: OpeRLConfig, env: DBSEnv, state: RunState) -> dict[str, np.ndarray]:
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
        "e_bar_mean": e_bar.mean(axis=1),
        "beta_bar_mean_mv2": beta_bar.mean(axis=1),
        "frac_r_a": np.mean(qoc_reward(e_bar, beta_bar, env.reward_config) == env.reward_config.r_a, axis=1),
        "states": np.stack([x["states"] for x in v]),
        "actions": np.stack([x["actions"] for x in v]),
        "rewards": rewards,
        "behavior_logp": np.stack([x["behavior_logp"] for x in v]),
        "e_bar": e_bar,
        "beta_bar_mv2": beta_bar,
        "n_pulses": np.stack([x["n_pulses"] for x in v]),
        "brain_seeds": np.array([int(x["brain_seed"]) for x in v], dtype=np.int64),
    }
    sel = state.selections
    n = len(state.agents)
    out.update(
        {
            "selection_episode": np.array([s["episode"] for s in sel], dtype=np.int64),
            "chosen": np.array([s["chosen"] for s in sel], dtype=np.int64),
            "estimate": np.array([s["estimate"] for s in sel], dtype=np.float64).reshape(-1, n),
            "estimate_stderr": np.array([s["estimate_stderr"] for s in sel], dtype=np.float64).reshape(-1, n),
            "truth": np.array([s["truth"] for s in sel], dtype=np.float64).reshape(-1, n),
            "regret": np.array([s["regret"] for s in sel], dtype=np.float64),
            "regret_uniform": np.array([s["regret_uniform"] for s in sel], dtype=np.float64),
            "rank_corr": np.array([s["rank_corr"] for s in sel], dtype=np.float64),
            "dlmdp_best_step": np.array([s["dlmdp_best_step"] for s in sel], dtype=np.int64),
        }
    )
    return out
