"""Fitted Q evaluation with the expectation over π (ope.md §5; Le et al. 2019), plus the small torch helpers the
neural estimators share (seeded MLPs, input standardisation).

Iterates Q_{k+1} = argmin_Q Σ_j (Q(s_j, u_j) − r_j − γ Σ_{u'} π(u'|s'_j) Q_k(s'_j, u'))² — the expectation over
π's actions, never the greedy action — and returns V̂ = mean over logged s_0 of Σ_u π(u|s_0) Q(s_0, u).

- ``kind == "discrete"``: the network maps the flattened, standardised state to one Q value per action and the
  expectation uses ``policy.probs``.
- ``kind == "scores"`` (pattern control): the network takes the state concatenated with the *executed* action, i.e.
  ``traj.env_actions`` (the top-k binary slot vector) when logged, else the score vector itself; the expectation over π
  is a Monte-Carlo mean over ``n_action_samples`` actions drawn once from π at every state (projected with
  :func:`dbsope.policy.project_scores` and the logged k when ``env_actions`` exists).

Every transition bootstraps, including the last logged step (episodes are truncated, not terminated), so FQE
estimates the γ-discounted value; it differs from the T-step value by at most γ^T·max|Q| (≈ 1e-6 at γ = 0.5, T = 20).
Training is deterministic under ``seed``: network initialisation and minibatches come from one seeded
``torch.Generator``, π's action samples from a numpy Generator spawned from the same SeedSequence.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from dbsope.data import Trajectories
from dbsope.ope.importance import flat_states
from dbsope.policy import Policy, action_sampler, top_k

__all__ = ["FQEConfig", "FQEResult", "fqe", "Standardizer", "make_mlp", "seed_streams"]


# ------------------------------------------------------------------ shared torch helpers


def seed_streams(seed: int | np.random.SeedSequence) -> tuple[torch.Generator, np.random.Generator]:
    """One seeded torch.Generator (init, minibatches) and one numpy Generator (policy sampling) from ``seed``."""
    ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(int(seed))
    torch_ss, np_ss = ss.spawn(2)
    g = torch.Generator().manual_seed(int(torch_ss.generate_state(1, np.uint64)[0] >> np.uint64(1)))
    return g, np.random.default_rng(np_ss)


def make_mlp(n_in: int, hidden: tuple[int, ...], n_out: int, generator: torch.Generator) -> nn.Sequential:
    """ReLU MLP whose weights are drawn from ``generator`` (PyTorch's default U(±1/√fan_in) scheme)."""
    layers: list[nn.Module] = []
    sizes = (n_in, *hidden, n_out)
    for a, b in zip(sizes[:-1], sizes[1:]):
        lin = nn.Linear(a, b)
        bound = 1.0 / np.sqrt(a)
        with torch.no_grad():
            nn.init.uniform_(lin.weight, -bound, bound, generator=generator)
            nn.init.uniform_(lin.bias, -bound, bound, generator=generator)
        layers += [lin, nn.ReLU()]
    return nn.Sequential(*layers[:-1])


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

    ``n_iterations`` Bellman backups (the error of a backup contracts by γ, so 25 leave 0.5^25 ≈ 3e-8 at γ = 0.5),
    each followed by ``steps_per_iteration`` Adam steps on minibatches of ``batch_size`` transitions; the learning
    rate decays linearly from ``lr`` to ``lr · lr_final_fraction`` over all steps (less SGD noise in the final Q).
    """

    hidden: tuple[int, ...] = (64, 64)
    n_iterations: int = 25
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


class _QModel:
    """Q(s, ·) for discrete actions, or Q(s, a) on action features for score actions."""

    def __init__(
        self, traj: Trajectories, policy: Policy, cfg: FQEConfig, gen: torch.Generator, rng: np.random.Generator
    ) -> None:
        self.discrete = traj.kind == "discrete"
        n, T = traj.n_episodes, traj.horizon
        s, s_next = flat_states(traj.states), flat_states(traj.next_states)
        self.std = Standardizer.fit(s)
        self.x, self.x_next = self.std(s), self.std(s_next)
        if self.discrete:
            self.n_actions = int(getattr(policy, "n_actions", 0) or np.asarray(policy.probs(s[:1])).shape[1])
            if traj.actions.max() >= self.n_actions or traj.actions.min() < 0:
                raise ValueError(f"logged actions must lie in [0, {self.n_actions}) for this policy")
            self.a = torch.as_tensor(traj.actions.reshape(-1), dtype=torch.int64)
            self.pi = torch.as_tensor(policy.probs(s), dtype=torch.float32)
            self.pi_next = torch.as_tensor(policy.probs(s_next), dtype=torch.float32)
            self.net = make_mlp(self.x.shape[1], cfg.hidden, self.n_actions, gen)
        else:
            executed = traj.executed_actions.reshape(n * T, -1).astype(np.float32)
            k = int(traj.env_actions.reshape(n * T, -1)[0].sum()) if traj.env_actions is not None else None
            self.a_feat = torch.as_tensor(executed)
            self.samples = self._sample(policy, s, cfg.n_action_samples, k, rng)
            self.samples_next = self._sample(policy, s_next, cfg.n_action_samples, k, rng)
            self.net = make_mlp(self.x.shape[1] + executed.shape[1], cfg.hidden, 1, gen)

    @staticmethod
    def _sample(policy: Policy, states: np.ndarray, K: int, k: int | None, rng: np.random.Generator) -> torch.Tensor:
        draw = action_sampler(policy, states)
        draws = []
        for _ in range(K):
            a = draw(rng)
            draws.append(top_k(a, k) if k is not None else a)
        return torch.as_tensor(np.stack(draws, 1).astype(np.float32))  # (N, K, D)

    def q_taken(self, idx: torch.Tensor) -> torch.Tensor:
        if self.discrete:
            return self.net(self.x[idx]).gather(1, self.a[idx, None])[:, 0]
        return self.net(torch.cat([self.x[idx], self.a_feat[idx]], 1))[:, 0]

    @torch.no_grad()
    def v(self, nxt: bool) -> torch.Tensor:
        """Σ_u π(u|s) Q(s, u) at every logged state (``nxt=False``) or next state, in chunks."""
        x = self.x_next if nxt else self.x
        out = []
        for lo in range(0, len(x), 4096):
            xs = x[lo : lo + 4096]
            if self.discrete:
                pi = (self.pi_next if nxt else self.pi)[lo : lo + 4096]
                out.append((self.net(xs) * pi).sum(1))
            else:
                smp = (self.samples_next if nxt else self.samples)[lo : lo + 4096]
                # first layer split into state and action parts: the state part is computed once, not K times
                first, d_s = self.net[0], xs.shape[1]
                h = (xs @ first.weight[:, :d_s].T + first.bias)[:, None] + smp @ first.weight[:, d_s:].T
                out.append(self.net[1:](h)[..., 0].mean(1))
        return torch.cat(out)


def fqe(
    traj: Trajectories, target: Policy, cfg: FQEConfig = FQEConfig(), *, seed: int = 0, horizon: int | None = None
) -> FQEResult:
    """Fitted Q evaluation of ``target`` on ``traj`` (ope.md §5); deterministic under ``seed``.

    ``horizon=None``: the γ-discounted (infinite-horizon) value, every transition bootstrapping. ``horizon=H`` (a
    diagnosis, docs/dlmdp_plus.md §FQE): the H-step value the IS family and the ground truth estimate — Q_0 ≡ 0 and
    exactly H backups (``cfg.n_iterations`` is ignored), so Q_H(s, u) = E[Σ_{j<H} γ^j r_j]."""
    gen, rng = seed_streams(seed)
    model = _QModel(traj, target, cfg, gen, rng)
    r = torch.as_tensor(traj.rewards.reshape(-1), dtype=torch.float32)
    N = len(r)
    opt = torch.optim.Adam(model.net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    n_iterations = cfg.n_iterations if horizon is None else int(horizon)
    if n_iterations < 1:
        raise ValueError(f"horizon must be None or >= 1, got {horizon}")
    total_steps = n_iterations * cfg.steps_per_iteration
    decay = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda k: 1.0 - (1.0 - cfg.lr_final_fraction) * k / max(total_steps - 1, 1)
    )
    losses = []
    for it in range(n_iterations):
        y = r if horizon is not None and it == 0 else r + float(traj.gamma) * model.v(nxt=True)
        acc = 0.0
        for _ in range(cfg.steps_per_iteration):
            idx = torch.randint(N, (min(cfg.batch_size, N),), generator=gen)
            loss = torch.mean((model.q_taken(idx) - y[idx]) ** 2)
            opt.zero_grad()
            loss.backward()
            opt.step()
            decay.step()
            acc += float(loss.detach())
        losses.append(acc / cfg.steps_per_iteration)
    n, T = traj.n_episodes, traj.horizon
    with torch.no_grad():
        q = torch.cat([model.q_taken(torch.arange(lo, min(lo + 4096, N))) for lo in range(0, N, 4096)])
    v = model.v(nxt=False).numpy().astype(np.float64).reshape(n, T)
    return FQEResult(
        value=float(v[:, 0].mean()),
        q_logged=q.numpy().astype(np.float64).reshape(n, T),
        v_logged=v,
        loss_history=np.array(losses),
    )
