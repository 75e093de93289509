"""Training of a learned simulator (Gao et al., ICCPS 2022, §4.1, eq. 21): the logged transitions (eq. 18), the
seeded episode split (stratified by behaviour policy for DL-MDP+), held-out windows for a k-step error, Adam on
the per-transition loss κ·KL + NLL with held-out model selection, and the history.
Shared by the DL-MDP (``dbsope.ope.dlmdp``) and its feed-forward ablation (``dbsope.ope.feedforward``).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from dbsope.config import quiet
from dbsope.data import Trajectories
from dbsope.ope.learned_model.core import ActionEncoding, LearnedMDP


@dataclass(frozen=True)
class TrainingHistory:
    """Loss terms per evaluation point, all per transition in standardised units.

    Row 0 is step 0 (the untrained model; its ``train_*`` are NaN). ``train_*`` are means over the steps since the
    previous point (``train_loss = κ·train_kl + train_nll``). On the held-out episodes, with noise fixed for the
    whole run: ``heldout_elbo = −(heldout_kl + heldout_nll)`` (κ = 1) and ``heldout_objective =
    −(κ·heldout_kl + heldout_nll)`` (eq. 21, the model-selection criterion; equal to the ELBO for κ = 1).
    """

    step: np.ndarray
    train_loss: np.ndarray
    train_kl: np.ndarray
    train_nll: np.ndarray
    heldout_elbo: np.ndarray
    heldout_kl: np.ndarray
    heldout_nll: np.ndarray
    heldout_objective: np.ndarray

    def to_dict(self) -> dict[str, list[float]]:
        return {f.name: getattr(self, f.name).tolist() for f in dataclasses.fields(self)}

    @staticmethod
    def from_dict(values: dict[str, list[float]]) -> TrainingHistory:
        return TrainingHistory(**{k: np.asarray(v) for k, v in values.items()})


@dataclass(frozen=True)
class FitResult:
    """A trained model (its parameters are those of ``best_step``), its history and the episode split."""

    model: LearnedMDP
    history: TrainingHistory
    best_step: int
    train_episodes: np.ndarray
    heldout_episodes: np.ndarray


def transitions(traj: Trajectories, action: ActionEncoding) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flattened (s_j, enc(u_j), [s_{j+1}, r_j]) arrays of a Trajectories (eq. 18), in episode-major order."""
    if traj.kind != action.policy_kind:
        raise ValueError(
            f"trajectories of kind {traj.kind!r} need an ActionEncoding for {traj.kind!r} actions; "
            f"got kind={action.kind!r} (for {action.policy_kind!r})"
        )
    n = traj.n_transitions
    s = traj.states.reshape(n, -1).astype(np.float32)
    u = action.encode(traj.executed_actions).reshape(n, action.dim)
    y = np.concatenate([traj.next_states.reshape(n, -1), traj.rewards.reshape(n, 1)], axis=1).astype(np.float32)
    return s, u, y


def seeded_streams(seed: int, n: int) -> list[np.random.SeedSequence]:
    """``n`` independent child streams of one integer seed (architecture.md §Conventions)."""
    return np.random.SeedSequence(seed).spawn(n)


def torch_generator(stream: np.random.SeedSequence) -> torch.Generator:
    return torch.Generator().manual_seed(int(stream.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1)))


def split_episodes(
    n_episodes: int, heldout_fraction: float, stream: np.random.SeedSequence
) -> tuple[np.ndarray, np.ndarray]:
    """Seeded split of episode indices into (train, held-out); at least one episode on each side."""
    if n_episodes < 2:
        raise ValueError(f"training needs at least 2 episodes (one held out), got {n_episodes}")
    n_held = min(n_episodes - 1, max(1, round(heldout_fraction * n_episodes)))
    perm = np.random.default_rng(stream).permutation(n_episodes)
    return np.sort(perm[n_held:]), np.sort(perm[:n_held])


def stratified_split(
    traj: Trajectories, heldout_fraction: float, stream: np.random.SeedSequence
) -> tuple[np.ndarray, np.ndarray]:
    """``split_episodes`` within each behaviour policy (``traj.policy_ids``), so every behaviour is held out in
    proportion: with 3 episodes per behaviour one of each, not possibly both of one behaviour's."""
    ids = np.asarray(traj.policy_ids)
    groups = np.unique(ids)
    if any((ids == g).sum() < 2 for g in groups):
        return split_episodes(traj.n_episodes, heldout_fraction, stream)
    train, held = [], []
    for g, sub in zip(groups, stream.spawn(len(groups)), strict=True):
        eps = np.flatnonzero(ids == g)
        tr, ho = split_episodes(len(eps), heldout_fraction, sub)
        train.append(eps[tr])
        held.append(eps[ho])
    return np.sort(np.concatenate(train)), np.sort(np.concatenate(held))


@dataclass(frozen=True)
class KStepData:
    """Held-out windows for the k-step error: start states (W, S), logged encoded actions (W, k, A), logged rewards
    (W, k) and logged next-state window means of the EI and beta rows (W, k, 2), all raw."""

    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    biomarkers: np.ndarray

    @staticmethod
    def from_trajectories(traj: Trajectories, action: ActionEncoding, horizon: int, stride: int = 1) -> KStepData:
        """Windows of ``horizon`` consecutive logged steps of every episode, starting at 0, stride, … ≤ T − horizon."""
        n, T = traj.n_episodes, traj.horizon
        k = min(horizon, T)
        starts = [(i, t) for i in range(n) for t in range(0, T - k + 1, stride)]
        ep, t0 = np.array([a for a, _ in starts]), np.array([b for _, b in starts])
        steps = t0[:, None] + np.arange(k)
        u = action.encode(traj.executed_actions)
        u = u.reshape(n, T, action.dim)
        nxt = traj.next_states.reshape(n, T, *traj.state_shape)
        bio = (
            nxt.reshape(n, T, traj.state_shape[0], -1).mean(-1)[..., :2]
            if len(traj.state_shape) == 2 and traj.state_shape[0] >= 2
            else nxt.reshape(n, T, -1)[..., :2]
        )
        return KStepData(
            traj.states[ep, t0].reshape(len(ep), -1).astype(np.float32),
            u[ep[:, None], steps],
            traj.rewards[ep[:, None], steps].astype(np.float64),
            bio[ep[:, None], steps],
        )


def train_model(
    model: LearnedMDP,
    traj: Trajectories,
    streams: list[np.random.SeedSequence],
    progress: bool | None = None,
    on_eval: Callable[[int, LearnedMDP], None] | None = None,
) -> FitResult:
    """Adam on the per-transition loss κ·KL + NLL (negative eq. 21) with held-out model selection.

    ``streams``: [split, init (already used to build ``model``), minibatches+noise, held-out noise]. Deterministic
    given the streams (CPU). ``progress=None`` shows a tqdm bar unless ``DBSOPE_QUIET`` is set. ``on_eval(step,
    model)`` is called at every held-out evaluation (diagnostics only; it must not change the model or its RNGs).
    """
    cfg = model.config
    kappa = float(getattr(cfg, "kappa", 0.0))
    train_ep, held_ep = split_episodes(traj.n_episodes, cfg.heldout_fraction, streams[0])
    s_tr, u_tr, y_tr = transitions(traj.select(train_ep), cfg.action)
    s_ho, u_ho, y_ho = transitions(traj.select(held_ep), cfg.action)
    model.fit_normalisers(s_tr, u_tr, y_tr)

    def standardised(s: np.ndarray, u: np.ndarray, y: np.ndarray) -> tuple[torch.Tensor, ...]:
        with torch.no_grad():
            return (
                model.state_norm(torch.as_tensor(s)),
                model.action_norm(torch.as_tensor(u)),
                model.target_norm(torch.as_tensor(y)),
            )

    S_tr, U_tr, Y_tr = standardised(s_tr, u_tr, y_tr)
    S_ho, U_ho, Y_ho = standardised(s_ho, u_ho, y_ho)
    gen = torch_generator(streams[2])
    noise_ho = torch.randn(len(S_ho), model.noise_dim, generator=torch_generator(streams[3]))
    optimiser = torch.optim.Adam(model.parameters(), lr=cfg.learning_rate)

    def heldout() -> tuple[float, float]:
        with torch.no_grad():
            held = model.loss_terms(S_ho, U_ho, Y_ho, noise_ho)
        return float(held["kl"].mean()), float(held["nll"].mean())

    h_kl, h_nll = heldout()  # step 0: the untrained model, the reference for "held-out ELBO improves"
    rows: list[tuple[float, ...]] = [
        (0, math.nan, math.nan, math.nan, -(h_kl + h_nll), h_kl, h_nll, -(kappa * h_kl + h_nll))
    ]
    best_objective, best_step, best_state = -(kappa * h_kl + h_nll), 0, copy.deepcopy(model.state_dict())
    running = torch.zeros(3)
    n_running = 0
    bar = progress_bar(cfg.n_steps, progress, desc=f"train {model.model_name}")
    for step in range(1, cfg.n_steps + 1):
        idx = torch.randint(len(S_tr), (cfg.batch_size,), generator=gen)
        noise = torch.randn(cfg.batch_size, model.noise_dim, generator=gen)
        terms = model.loss_terms(S_tr.index_select(0, idx), U_tr.index_select(0, idx), Y_tr.index_select(0, idx), noise)
        kl, nll = terms["kl"].mean(), terms["nll"].mean()
        loss = kappa * kl + nll
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        running += torch.stack([loss.detach(), kl.detach(), nll.detach()])
        n_running += 1
        if step % cfg.eval_every == 0 or step == cfg.n_steps:
            h_kl, h_nll = heldout()
            tr_loss, tr_kl, tr_nll = (running / n_running).tolist()
            objective = -(kappa * h_kl + h_nll)
            rows.append((step, tr_loss, tr_kl, tr_nll, -(h_kl + h_nll), h_kl, h_nll, objective))
            if on_eval is not None:
                on_eval(step, model)
            running.zero_()
            n_running = 0
            if objective > best_objective:
                best_objective, best_step, best_state = objective, step, copy.deepcopy(model.state_dict())
            bar.set_postfix(loss=f"{tr_loss:.3f}", kl=f"{tr_kl:.3f}", heldout_elbo=f"{-(h_kl + h_nll):.3f}")
            if cfg.patience is not None and (step - best_step) >= cfg.patience * cfg.eval_every:
                break
        bar.update(1)
    bar.close()
    model.load_state_dict(best_state)
    model.eval()
    cols = np.asarray(rows, dtype=np.float64).T
    history = TrainingHistory(cols[0].astype(np.int64), *cols[1:])
    return FitResult(model, history, best_step, train_ep, held_ep)


def progress_bar(total: int, progress: bool | None, desc: str) -> Any:
    """A tqdm bar over ``total`` steps; ``progress=None`` shows it unless ``DBSOPE_QUIET`` is set."""
    from tqdm.auto import tqdm

    disable = quiet() if progress is None else not progress
    return tqdm(total=total, desc=desc, disable=disable, mininterval=1.0)
