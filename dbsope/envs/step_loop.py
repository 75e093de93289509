"""The one step loop every caller shares: reset the brains, then per window act → execute → step → record.

Rollouts (``dbsope.envs.rollout``), RL training (``dbsope.agents.train_loop``) and Algorithm 1's patient visits
(``dbsope.experiments.ope_rl_algorithm``) differ only in how they act and what they do after a step (a learner
observes and updates); both are callbacks here. The environment executes what ``env.execute`` makes of the policy
actions (pattern control: the top-k projection of the score vectors, eq. 2; frequency control: the indices).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from dbsope.envs.core import DBSEnv, StepResult

Act = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
"""states (B, 2, l) → (policy actions (B, ...), log-propensities (B,))."""
OnStep = Callable[[np.ndarray, np.ndarray, StepResult], None]
"""(s_j, the policy actions as ``act`` returned them, the step's result) → None, after every step."""


@dataclass
class EpisodeRecord:
    """The transitions of one batch of B episodes of T steps."""

    states: np.ndarray
    """(B, T, 2, l) float32: s_j."""
    actions: np.ndarray
    """(B, T, ...): the policy actions, as ``env.action_dtype``."""
    env_actions: np.ndarray
    """(B, T, ...): the executed actions (int8 pulses, int64 frequency indices)."""
    rewards: np.ndarray
    """(B, T) float64."""
    next_states: np.ndarray
    behavior_logp: np.ndarray
    """(B, T) float64."""
    e_bar: np.ndarray
    beta_bar_mv2: np.ndarray
    n_pulses: np.ndarray
    """(B, T) int64: DBS pulses delivered per window."""
    env_s: float
    """Wall seconds in ``reset`` and ``step``."""
    agent_s: float
    """Wall seconds in ``act`` and ``on_step``."""


def run_episodes(
    env: DBSEnv, seeds: Sequence[int] | np.ndarray, act: Act, n_steps: int, on_step: OnStep | None = None
) -> EpisodeRecord:
    """``n_steps`` windows of the brains ``seeds`` (one episode each, ``env.reset``), acting with ``act``."""
    t0 = time.perf_counter()
    s = env.reset(seeds)
    env_s, agent_s = time.perf_counter() - t0, 0.0
    B, T = len(s), int(n_steps)
    states = np.empty((B, T, *s.shape[1:]), dtype=np.float32)
    next_states = np.empty_like(states)
    rewards, logp, e_bar, beta_bar = (np.empty((B, T)) for _ in range(4))
    n_pulses = np.empty((B, T), dtype=np.int64)
    actions: np.ndarray | None = None
    executed_log: np.ndarray | None = None
    for t in range(T):
        t0 = time.perf_counter()
        a, lp = act(s)
        executed = env.execute(a)
        t1 = time.perf_counter()
        res = env.step(executed)
        t2 = time.perf_counter()
        if on_step is not None:
            on_step(s, a, res)
        agent_s += (t1 - t0) + (time.perf_counter() - t2)
        env_s += t2 - t1
        if actions is None or executed_log is None:
            actions = np.empty((B, T, *np.shape(a)[1:]), dtype=env.action_dtype)
            executed_log = np.empty((B, T, *executed.shape[1:]), dtype=executed.dtype)
        states[:, t], next_states[:, t], rewards[:, t] = s, res.states, res.rewards
        actions[:, t], executed_log[:, t], logp[:, t] = a, executed, lp
        e_bar[:, t], beta_bar[:, t], n_pulses[:, t] = res.info["e_bar"], res.info["beta_bar"], res.info["n_pulses"]
        s = res.states
    assert actions is not None and executed_log is not None
    return EpisodeRecord(
        states, actions, executed_log, rewards, next_states, logp, e_bar, beta_bar, n_pulses, env_s, agent_s
    )
