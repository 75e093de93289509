"""DL-MDP+: the paper's deep latent MDP (§4.1, eqs. 16–25) with what the diagnosis says it lacks (docs/dlmdp_plus.md).

Structure unchanged from ``dbsope.ope.dlmdp``: prior p(z) = N(0, I), encoder q_φ(z|s) (eq. 22), decoder
p_ψ(s_{j+1}, r_j | z_j, u_j) (eq. 23), the κ-weighted ELBO of eq. 21 with the reparameterisations of eqs. 24–25,
rollouts by eqs. 16–17. What is added, each against a measured failure of the paper's variant on the stored
behaviour data (docs/dlmdp_plus.md §Diagnosis):

- an **ensemble** of ``ensemble_size`` encoder–decoder pairs trained as one batched network, each member on its own
  minibatches; in rollouts episode e is simulated by member e mod K (PETS "TS-∞": one member per episode), so
  the estimate averages over the members' disagreement where the data are thin;
- a **bounded decoder σ**: σ_ψ ∈ (``min_std``, ``min_std + max_std``) with soft bounds (PETS), against held-out
  NLL blowing up from overconfident σ while the held-out squared error stays flat;
- **weight decay** (AdamW), against the means overfitting the 200-dimensional pattern action;
- **free bits** (optional): KL per latent dimension below ``free_bits`` nats is not penalised (eq. 21 otherwise);
- **selection by the held-out k-step error**: every ``eval_every`` steps the model rolls the held-out behaviour
  episodes forward ``selection_horizon`` steps through their logged actions from every ``window_stride``-th start
  time (the held-out split is stratified by behaviour policy), and the checkpoint
  with the smallest mean squared error of the predicted discounted reward sum Σ_j γ^j r_j is kept (the quantity OPE
  needs); the held-out ELBO is recorded beside it. Never a ground-truth return.

Rollouts use the decoder's mean reward (``sample_reward=False``: the same expectation, less Monte-Carlo noise) and,
by default, its mean next state (``state_noise = 0``, chosen by the k-step error over eq. 25's sample).
The config, the ensemble networks, the model and the k-step error are in ``dbsope.ope.dlmdp_plus_model``; this module
reads top to bottom: training → evaluation.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from dbsope.data import Trajectories
from dbsope.ope.dlmdp_plus_model import DLMDPPlus, DLMDPPlusConfig, kstep_error
from dbsope.ope.learned_model import (
    FitResult,
    KStepData,
    RolloutConfig,
    TrainingHistory,
    ValueEstimate,
    rollout,
    seeded_streams,
    stratified_split,
    torch_generator,
    transitions,
)
from dbsope.policy import Policy

__all__ = [
    "DLMDPPlusConfig",
    "DLMDPPlus",
    "PlusFit",
    "fit_dlmdp_plus",
    "evaluate_policies_plus",
    "kstep_error",
    "KStepData",
    "stratified_split",
]


# ============================================================================================ 5. training
@dataclass(frozen=True)
class PlusFit:
    """A trained DL-MDP+ (parameters of ``best_step``), the ELBO history (``TrainingHistory``, per transition,
    member mean), the k-step history (``kstep``: step → errors), per-latent-dimension held-out KL at each
    evaluation (``kl_dims``, (E, d) member mean), the decoder σ (``decoder_std``, (E, 3): EI rows, beta rows,
    reward; held-out mean), the split and the fit time."""

    fit: FitResult
    kstep: dict[str, np.ndarray]
    kl_dims: np.ndarray
    decoder_std: np.ndarray
    fit_s: float

    @property
    def model(self) -> DLMDPPlus:
        return self.fit.model  # type: ignore[return-value]

    @property
    def best_step(self) -> int:
        return self.fit.best_step


def _group_means(v: torch.Tensor, state_shape: tuple[int, ...]) -> list[float]:
    """[EI rows, beta rows, reward] means of a (..., S + 1) tensor (a flat state gives [all, all, reward])."""
    flat = v.reshape(-1, v.shape[-1])
    S = flat.shape[1] - 1
    half = S // 2 if len(state_shape) == 2 and state_shape[0] == 2 else S
    return [
        float(flat[:, :half].mean()),
        float(flat[:, S - half if half < S else 0 : S].mean()),
        float(flat[:, S].mean()),
    ]


def fit_dlmdp_plus(traj: Trajectories, config: DLMDPPlusConfig) -> PlusFit:
    """Train DL-MDP+ on logged trajectories: AdamW on κ·KL (free bits per dimension) + NLL (negative eq. 21) per
    member, each member on its own minibatches; keep the checkpoint with the smallest held-out k-step return error.

    Deterministic given ``config.seed``: streams [split, init, minibatches + noise, held-out noise]."""
    t0 = time.perf_counter()
    cfg = config
    streams = seeded_streams(cfg.seed, 4)
    model = DLMDPPlus(cfg, traj.state_shape, torch_generator(streams[1]))
    train_ep, held_ep = stratified_split(traj, cfg.heldout_fraction, streams[0])
    s_tr, u_tr, y_tr = transitions(traj.select(train_ep), cfg.action)
    s_ho, u_ho, y_ho = transitions(traj.select(held_ep), cfg.action)
    model.fit_normalisers(s_tr, u_tr, y_tr)
    with torch.no_grad():
        S_tr, U_tr, Y_tr = (
            model.state_norm(torch.as_tensor(s_tr)),
            model.action_norm(torch.as_tensor(u_tr)),
            model.target_norm(torch.as_tensor(y_tr)),
        )
        S_ho, U_ho, Y_ho = (
            model.state_norm(torch.as_tensor(s_ho)),
            model.action_norm(torch.as_tensor(u_ho)),
            model.target_norm(torch.as_tensor(y_ho)),
        )
    K = cfg.ensemble_size
    gen, held_gen = torch_generator(streams[2]), torch_generator(streams[3])
    noise_ho = torch.randn(len(S_ho), model.noise_dim, generator=held_gen)
    windows = KStepData.from_trajectories(traj.select(held_ep), cfg.action, cfg.selection_horizon, cfg.window_stride)
    noise_k = torch.randn(windows.rewards.shape[1], len(windows.rewards), model.noise_dim, generator=held_gen)
    optimiser = torch.optim.AdamW(model.parameters(), lr=cfg.learning_rate, weight_decay=cfg.weight_decay)
    ex = lambda t: t.unsqueeze(0).expand(K, *t.shape)  # noqa: E731

    def evaluate() -> tuple[dict[str, float], float, float, np.ndarray, list[float]]:
        model.eval()
        with torch.no_grad():
            terms = model.loss_terms(ex(S_ho), ex(U_ho), ex(Y_ho), ex(noise_ho))
            mu_z, _ = model.encoder(ex(S_ho))
            _, sd_y = model.decoder(torch.cat([mu_z, ex(U_ho)], -1))
        err = kstep_error(model, windows, cfg.gamma, noise_k)
        model.train()
        return (
            err,
            float(terms["kl"].mean()),
            float(terms["nll"].mean()),
            terms["kl_dims"].mean(dim=(0, 1)).numpy(),
            _group_means(sd_y, model.state_shape),
        )

    rows: list[tuple[float, ...]] = []
    kstep: dict[str, list[float]] = {"step": []}
    kl_dims: list[np.ndarray] = []
    dec_std: list[list[float]] = []

    def record(step: int, train: tuple[float, float, float]) -> float:
        err, h_kl, h_nll, kd, sd = evaluate()
        rows.append((step, *train, -(h_kl + h_nll), h_kl, h_nll, -(cfg.kappa * h_kl + h_nll)))
        kstep["step"].append(step)
        for name, v in err.items():
            kstep.setdefault(name, []).append(v)
        kl_dims.append(kd)
        dec_std.append(sd)
        return err["return_mse"]

    best = record(0, (math.nan, math.nan, math.nan))
    best_step, best_state = 0, copy.deepcopy(model.state_dict())
    running, n_running = torch.zeros(3), 0
    for step in range(1, cfg.n_steps + 1):
        idx = torch.randint(len(S_tr), (K, cfg.batch_size), generator=gen)
        noise = torch.randn(K, cfg.batch_size, model.noise_dim, generator=gen)
        flat = idx.reshape(-1)
        batch = [t.index_select(0, flat).view(K, cfg.batch_size, -1) for t in (S_tr, U_tr, Y_tr)]
        terms = model.loss_terms(*batch, noise)
        kl_pen = torch.clamp(terms["kl_dims"].mean(1), min=cfg.free_bits).sum(-1).mean()
        kl, nll = terms["kl"].mean(), terms["nll"].mean()
        loss = cfg.kappa * kl_pen + nll
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        running += torch.stack([(cfg.kappa * kl + nll).detach(), kl.detach(), nll.detach()])
        n_running += 1
        if step % cfg.eval_every == 0 or step == cfg.n_steps:
            err = record(step, tuple((running / n_running).tolist()))  # type: ignore[arg-type]
            running.zero_()
            n_running = 0
            if err < best:
                best, best_step, best_state = err, step, copy.deepcopy(model.state_dict())
            if cfg.patience is not None and (step - best_step) >= cfg.patience * cfg.eval_every:
                break
    model.load_state_dict(best_state)
    model.eval()
    cols = np.asarray(rows, dtype=np.float64).T
    history = TrainingHistory(cols[0].astype(np.int64), *cols[1:])
    fit = FitResult(model, history, best_step, train_ep, held_ep)
    return PlusFit(
        fit,
        {k: np.asarray(v) for k, v in kstep.items()},
        np.asarray(kl_dims),
        np.asarray(dec_std),
        time.perf_counter() - t0,
    )


# ============================================================================================ 6. evaluation
def evaluate_policies_plus(
    model: DLMDPPlus, policies: Sequence[Policy], traj: Trajectories, n_episodes: int, horizon: int, seed: int
) -> list[ValueEstimate]:
    """Model-based OPE (§4.1, eqs. 16–17) with one ensemble member per episode (PETS "TS-∞"): episode e of every
    target is simulated by member e mod K from the same logged initial state and noise (common random numbers,
    ``dbsope.ope.learned_model.rollout``), with the decoder's mean reward; V̂ is the mean over the episodes, its standard
    error over episodes."""
    K = model.n_members
    if n_episodes < 2 * K:
        raise ValueError(f"n_episodes must be >= 2 * ensemble_size = {2 * K}, got {n_episodes}")
    model.row_members = torch.arange(len(policies) * n_episodes) % n_episodes % K
    try:
        ro = rollout(
            model,
            policies,
            traj.states[:, 0],
            traj.gamma,
            RolloutConfig(n_episodes=n_episodes, horizon=horizon, sample_reward=False, seed=seed),
        )
    finally:
        model.row_members = None
    return [ValueEstimate(float(g.mean()), float(g.std(ddof=1) / math.sqrt(len(g))), g, horizon) for g in ro.returns]
