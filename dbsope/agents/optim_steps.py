"""The gradient-step pieces of the RL agents' updates (paper eqs. 10, 11, 15) in bit-identical, lower-overhead forms.

Each function gives exactly the numbers of the torch call it replaces (``tests/test_step_loop_identity.py`` holds
digests of training recorded on the plain calls): the same per-tensor CPU kernels in the same order, less Python
per parameter. On CPU torch's foreach ops loop over the per-tensor kernels, so they round exactly like them.
"""

from __future__ import annotations

import torch
from torch import nn


def polyak(target: nn.Module, source: nn.Module, tau: float) -> None:
    """θ' ← (1 − τ) θ' + τ θ."""
    polyak_params(list(target.parameters()), list(source.parameters()), tau)


def polyak_params(targets: list[torch.Tensor], sources: list[torch.Tensor], tau: float) -> None:
    """``polyak`` on parameter lists: ``mul_(1 − τ)`` then ``add_(θ, alpha=τ)`` per tensor, one foreach call each."""
    with torch.no_grad():
        torch._foreach_mul_(targets, 1.0 - tau)
        torch._foreach_add_(targets, sources, alpha=tau)


def foreach_step(opt: torch.optim.Optimizer) -> None:
    """``opt.step()`` on the multi-tensor (foreach) path: on CPU the per-tensor kernels of the default single-tensor
    path in the same order. The flag is set for the step only, so the optimiser's ``state_dict`` (the stored learner
    state) keeps its default ``foreach=None``."""
    saved = [g["foreach"] for g in opt.param_groups]
    for g in opt.param_groups:
        g["foreach"] = True
    try:
        opt.step()
    finally:
        for g, f in zip(opt.param_groups, saved, strict=True):
            g["foreach"] = f


def clip_grad_norm(params: list[torch.Tensor], max_norm: float) -> torch.Tensor:
    """``nn.utils.clip_grad_norm_(params, max_norm)`` (2-norm) for CPU tensors of one dtype, returning the total norm.

    The same ops as torch's foreach path; the scaling is skipped when its clamped coefficient is exactly 1, where it
    would multiply every gradient by 1.0 (an exact no-op)."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.tensor(0.0)
    with torch.no_grad():
        total = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads, 2.0)), 2.0)
        coef = torch.clamp(float(max_norm) / (total + 1e-6), max=1.0)
        if coef.item() != 1.0:
            torch._foreach_mul_(grads, coef)
    return total
