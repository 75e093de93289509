"""Fitted Q evaluation with the expectation over π (ope.md §5; Le et al. 2019), plus the small torch helpers the
neural estimators share (seeded MLPs, input standardisation).

Iterates Q_{k+1} = argmin_Q Σ_j (Q(s_j, u_j) − r_j − γ Σ_{u'} π(u'|s'_j) Q_k(s'_j, u'))² — the expectation over
π's actions, never the greedy action — and returns V̂ = mean over logged s_0 of Σ_u π(u|s_0) Q(s_0, u).

- ``kind == "discrete"``: the network maps the flattened, standardised state to one Q value per action and the
  expectation uses ``policy.probs``.
- ``kind == "scores"`` (pattern control): the network takes the state concatenated with the *executed* action, i.e.
  ``traj.env_actions`` (the top-k binary slot vector) when logged, else the score vector itself; the expectation over π
  is a Monte-Carlo mean over ``n_action_samples`` actions drawn once from π at every state by
  :func:`dbsope.policy.distribution_sampler` (π's distribution, float32 noise; projected with
  :func:`dbsope.policy.project_scores` and the logged k when ``env_actions`` exists); a next state that is the
  episode's following logged state shares that state's draws.

Every transition bootstraps, including the last logged step (episodes are truncated, not terminated), so FQE
estimates the γ-discounted value; it differs from the T-step value by at most γ^T·max|Q| (≈ 1e-6 at γ = 0.5, T = 20).
Training is deterministic under ``seed``: network initialisation and minibatches come from one seeded
``torch.Generator``, π's action samples from a numpy Generator spawned from the same SeedSequence.
:func:`fqe_many` fits many targets side by side, each with its own seed, each as :func:`fqe` fits it alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from dbsope.data import Trajectories
from dbsope.ope.importance import flat_states
from dbsope.ope.stacked import StackedMLP, make_mlp, seed_streams
from dbsope.policy import Policy, distribution_sampler, top_k

__all__ = ["FQEConfig", "FQEResult", "fqe", "fqe_many", "Standardizer", "make_mlp", "seed_streams"]


# ------------------------------------------------------------------ shared torch helpers


@dataclass(frozen=True)
class Standardizer:
    """x ↦ (x − mean) / std per flattened feature; constant features get std 1."""

    mean: np.ndarray
    std: np.ndarray

    @staticmethod
    def fit(x: np.ndarray) -> Standardizer:
        x = np.asarray(x, dtype=np.float64).reshape(len(x), -1)
        std = x.std(0)
        return Standardizer(x.mean(0), np.where(std > 1e-8, std, 1.0))

    def __call__(self, x: np.ndarray) -> torch.Tensor:
        x = np.asarray(x, dtype=np.float64).reshape(len(x), -1)
        return torch.as_tensor((x - self.mean) / self.std, dtype=torch.float32)


def _check_positive(cfg: object, names: tuple[str, ...]) -> None:
    for name in names:
        if getattr(cfg, name) <= 0:
            raise ValueError(f"{type(cfg).__name__}.{name} must be > 0, got {getattr(cfg, name)}")


# ------------------------------------------------------------------ FQE


@dataclass(frozen=True)
class FQEConfig:
    """FQE hyperparameters, sized for the paper's data (12 000 transitions, 40-number states).

    ``n_iterations`` Bellman backups (the error of a backup contracts by γ, so 15 leave 0.5^15 ≈ 3e-5 at γ = 0.5),
    each followed by ``steps_per_iteration`` Adam steps on minibatches of ``batch_size`` transitions; the learning
    rate decays linearly from ``lr`` to ``lr · lr_final_fraction`` over all steps (less SGD noise in the final Q).
    """

    hidden: tuple[int, ...] = (64, 64)
    n_iterations: int = 15
    steps_per_iteration: int = 100
    batch_size: int = 256
    lr: float = 1e-3
    lr_final_fraction: float = 0.1
    weight_decay: float = 0.0
    n_action_samples: int = 8

    def __post_init__(self) -> None:
        _check_positive(self, ("n_iterations", "steps_per_iteration", "batch_size", "lr", "n_action_samples"))
        if not 0 < self.lr_final_fraction <= 1:
            raise ValueError(f"FQEConfig.lr_final_fraction must be in (0, 1], got {self.lr_final_fraction}")
        if self.weight_decay < 0:
            raise ValueError(f"FQEConfig.weight_decay must be >= 0, got {self.weight_decay}")


@dataclass(frozen=True)
class FQEResult:
    """V̂ and the fitted Q on the logged data: ``q_logged[i, t]`` = Q̂(s_t, u_t), ``v_logged[i, t]`` =
    Σ_u π(u|s_t) Q̂(s_t, u) (shape (n, T), what DR needs), ``loss_history`` the mean TD loss per iteration."""

    value: float
    q_logged: np.ndarray
    v_logged: np.ndarray
    loss_history: np.ndarray


def _evaluation_states(traj: Trajectories) -> tuple[np.ndarray, np.ndarray]:
    """The states V̂ is evaluated at, (N + E, *S): every logged state, then the E next states that are not the
    episode's following logged state (the last step's, for data logged as episodes); and the row of each next state
    among them, (N,). V̂(s') then reuses the estimate (and, for score actions, π's samples) at the logged state s'."""
    n, T = traj.n_episodes, traj.horizon
    s, s_next = flat_states(traj.states), flat_states(traj.next_states)
    follows = np.zeros((n, T), dtype=bool)
    follows[:, :-1] = np.all(s_next.reshape(n, T, -1)[:, :-1] == s.reshape(n, T, -1)[:, 1:], axis=-1)
    extra = ~follows.reshape(-1)
    row = np.arange(n * T) + 1
    row[extra] = n * T + np.arange(int(extra.sum()))
    return np.concatenate([s, s_next[extra]]), row


class _QModels:
    """Q_j(s, ·) for discrete actions, or Q_j(s, a) on action features for score actions, for every target j; target
    j's network and π_j's action samples come from ``seed_streams(seeds[j])``, which then draws j's minibatches.

    V̂_j is evaluated once per backup at the logged states and the next states that are none of them
    (:func:`_evaluation_states`), with π_j's ``n_action_samples`` draws at each such state made once. Top-k slot
    actions enter the first layer as the sum of the weight columns of their k slots (``embedding_bag``), the
    product with the 0/1 vector without its D − k zeros."""

    def __init__(self, traj: Trajectories, policies: list[Policy], cfg: FQEConfig, seeds: list[int]) -> None:
        self.discrete = traj.kind == "discrete"
        n, T = traj.n_episodes, traj.horizon
        s = flat_states(traj.states)
        self.std = Standardizer.fit(s)
        states, self.next_row = _evaluation_states(traj)
        self.n_logged = n * T
        self.x, self.x_eval = self.std(s), self.std(states)
        streams = [seed_streams(sd) for sd in seeds]
        self.generators = [g for g, _ in streams]
        self.k: int | None = None
        if self.discrete:
            sizes = {int(getattr(pi, "n_actions", 0) or np.asarray(pi.probs(s[:1])).shape[1]) for pi in policies}
            if len(sizes) != 1:
                raise ValueError(f"every target must have the same number of actions, got {sorted(sizes)}")
            self.n_actions = sizes.pop()
            if traj.actions.max() >= self.n_actions or traj.actions.min() < 0:
                raise ValueError(f"logged actions must lie in [0, {self.n_actions}) for this policy")
            self.a = torch.as_tensor(traj.actions.reshape(-1), dtype=torch.int64)
            self.pi = torch.stack([torch.as_tensor(pi.probs(states), dtype=torch.float32) for pi in policies])
            self.inputs = self.x
            self.net = StackedMLP(self.x.shape[1], cfg.hidden, self.n_actions, self.generators)
        else:
            executed = traj.executed_actions.reshape(n * T, -1).astype(np.float32)
            if traj.env_actions is not None:
                self.k = int(traj.env_actions.reshape(n * T, -1)[0].sum())
            self.inputs = torch.cat([self.x, torch.as_tensor(executed)], 1)
            K = cfg.n_action_samples
            self.samples = [self._sample(pi, states, K, self.k, rng) for pi, (_, rng) in zip(policies, streams)]
            self.net = StackedMLP(self.inputs.shape[1], cfg.hidden, 1, self.generators)

    @staticmethod
    def _sample(policy: Policy, states: np.ndarray, K: int, k: int | None, rng: np.random.Generator) -> torch.Tensor:
        """π's K actions at each state: the slots of the k executed pulses (R, K, k) int32 when ``k`` is given
        (:func:`~dbsope.policy.top_k`, slots in increasing order), else the score vectors (R, K, D) float32."""
        draw = distribution_sampler(policy, states)
        if k is None:
            return torch.as_tensor(np.stack([draw(rng, None).astype(np.float32) for _ in range(K)], 1))
        R = len(states)
        slots = np.empty((R, K, k), dtype=np.int32)
        for i in range(K):
            chosen = top_k(draw(rng, None), k)
            slots[:, i] = np.flatnonzero(chosen).reshape(R, k) - (np.arange(R) * chosen.shape[1])[:, None]
        return torch.from_numpy(slots)

    def q_taken(self, idx: torch.Tensor) -> torch.Tensor:
        """Q_j(s_i, u_i) at the logged transitions ``idx``, one row of indices per target (J, B) or shared (B,):
        (J, B)."""
        rows = self.inputs.index_select(0, idx.reshape(-1)).reshape(*idx.shape, -1)
        out = self.net(rows)
        if self.discrete:
            a = self.a[idx]
            return out.gather(2, (a if a.ndim == 2 else a.expand(len(out), -1))[..., None])[..., 0]
        return out[..., 0]

    @torch.no_grad()
    def v(self, nxt: bool) -> torch.Tensor:
        """Σ_u π_j(u|s) Q_j(s, u) at every logged state (``nxt=False``) or next state: (J, N)."""
        v = self._v_eval()
        return v[:, self.next_row] if nxt else v[:, : self.n_logged]

    def _v_eval(self) -> torch.Tensor:
        """V̂_j at the evaluation states (J, N + E), in chunks."""
        x = self.x_eval
        out = []
        for lo in range(0, len(x), 4096):
            xs = x[lo : lo + 4096]
            if self.discrete:
                out.append((self.net(xs) * self.pi[:, lo : lo + 4096]).sum(2))
                continue
            # first layer split into state and action parts: the state part is computed once, not K times
            w, b, d_s = self.net.weights[0], self.net.biases[0], xs.shape[1]
            vs = []
            for j, smp in enumerate(self.samples):
                a = smp[lo : lo + 4096]
                if self.k is None:
                    act = a @ w[j, :, d_s:].T
                else:
                    cols = w[j, :, d_s:].T.contiguous()
                    act = nn.functional.embedding_bag(a.reshape(-1, self.k), cols, mode="sum").reshape(*a.shape[:2], -1)
                h = (xs @ w[j, :, :d_s].T + b[j])[:, None] + act
                for wl, bl in zip(self.net.weights[1:], self.net.biases[1:], strict=True):
                    h = torch.addmm(bl[j], h.relu_().reshape(-1, h.shape[-1]), wl[j].T).reshape(*h.shape[:-1], -1)
                vs.append(h[..., 0].mean(1))
            out.append(torch.stack(vs))
        return torch.cat(out, 1)


def fqe_many(
    traj: Trajectories,
    targets: list[Policy],
    cfg: FQEConfig = FQEConfig(),
    *,
    seeds: list[int],
    horizon: int | None = None,
) -> list[FQEResult]:
    """Fitted Q evaluation of every target on ``traj`` at once (ope.md §5), target j with seed ``seeds[j]``.

    Target j's network, π_j's action samples and j's minibatches come from ``seed_streams(seeds[j])``, drawn in
    the order :func:`fqe` of one target draws them; the J networks are trained side by side (one batched product
    per layer, :class:`~dbsope.ope.stacked.StackedMLP`), each on the gradient of its own TD loss with Adam per
    element, so target j's fit is that of ``fqe(traj, targets[j], cfg, seed=seeds[j])`` whatever the other targets
    (up to float rounding of the batched products). ``horizon=None``: the γ-discounted (infinite-horizon) value,
    every transition bootstrapping. ``horizon=H`` (a diagnosis, docs/dlmdp_plus.md §FQE): the H-step value the IS
    family and the ground truth estimate — Q_0 ≡ 0 and exactly H backups (``cfg.n_iterations`` is ignored), so
    Q_H(s, u) = E[Σ_{j<H} γ^j r_j]."""
    if not targets:
        raise ValueError("targets must hold at least one policy")
    if len(seeds) != len(targets):
        raise ValueError(f"seeds must hold one seed per target ({len(targets)}), got {len(seeds)}")
    n_iterations = cfg.n_iterations if horizon is None else int(horizon)
    if n_iterations < 1:
        raise ValueError(f"horizon must be None or >= 1, got {horizon}")
    model = _QModels(traj, list(targets), cfg, [int(sd) for sd in seeds])
    r = torch.as_tensor(traj.rewards.reshape(-1), dtype=torch.float32)
    N, J, B = len(r), len(targets), min(cfg.batch_size, len(r))
    opt = torch.optim.Adam(model.net.parameters, lr=cfg.lr, weight_decay=cfg.weight_decay, foreach=True)
    total_steps = n_iterations * cfg.steps_per_iteration
    decay = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda k: 1.0 - (1.0 - cfg.lr_final_fraction) * k / max(total_steps - 1, 1)
    )
    losses = torch.empty(n_iterations, cfg.steps_per_iteration, J)
    for it in range(n_iterations):
        y = r.expand(J, N) if horizon is not None and it == 0 else r + float(traj.gamma) * model.v(nxt=True)
        for step in range(cfg.steps_per_iteration):
            idx = torch.stack([torch.randint(N, (B,), generator=g) for g in model.generators])
            loss = torch.mean((model.q_taken(idx) - y.gather(1, idx)) ** 2, dim=1)
            opt.zero_grad()
            loss.sum().backward()
            opt.step()
            decay.step()
            losses[it, step] = loss.detach()
    n, T = traj.n_episodes, traj.horizon
    with torch.no_grad():
        q = torch.cat([model.q_taken(torch.arange(lo, min(lo + 4096, N))) for lo in range(0, N, 4096)], 1)
    v = model.v(nxt=False).numpy().astype(np.float64).reshape(J, n, T)
    q_logged = q.numpy().astype(np.float64).reshape(J, n, T)
    # the mean TD loss per iteration, summed step by step in float64 as fqe always has
    history = np.cumsum(losses.numpy().astype(np.float64), axis=1)[:, -1] / cfg.steps_per_iteration
    return [
        FQEResult(value=float(v[j, :, 0].mean()), q_logged=q_logged[j], v_logged=v[j], loss_history=history[:, j])
        for j in range(J)
    ]


def fqe(
    traj: Trajectories, target: Policy, cfg: FQEConfig = FQEConfig(), *, seed: int = 0, horizon: int | None = None
) -> FQEResult:
    """Fitted Q evaluation of ``target`` on ``traj`` (ope.md §5): :func:`fqe_many` of the one target; deterministic
    under ``seed``."""
    return fqe_many(traj, [target], cfg, seeds=[seed], horizon=horizon)[0]
