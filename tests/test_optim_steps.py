"""dbsope.agents.optim_steps gives exactly the numbers of the torch calls it replaces (bitwise, seeded tensors)."""

from __future__ import annotations

import copy

import pytest
import torch
from torch import nn

from dbsope.agents.optim_steps import clip_grad_norm, foreach_step, polyak, polyak_params

torch.set_num_threads(1)


def _net(seed: int) -> nn.Sequential:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(40, 256), nn.ReLU(), nn.Linear(256, 200), nn.Sigmoid())


def _set_grads(net: nn.Module, seed: int, scale: float) -> None:
    g = torch.Generator().manual_seed(seed)
    for p in net.parameters():
        p.grad = scale * torch.randn(p.shape, generator=g)


def _equal(a: nn.Module, b: nn.Module) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a.parameters(), b.parameters(), strict=True))


@pytest.mark.parametrize("scale", [1e-3, 10.0])
def test_clip_grad_norm_matches_torch_clipping_or_not(scale: float) -> None:
    """scale 1e-3: total norm far below max_norm = 1 (no clipping); 10: far above (every gradient scaled)."""
    a, b = _net(0), _net(0)
    _set_grads(a, 1, scale)
    _set_grads(b, 1, scale)
    want = nn.utils.clip_grad_norm_(a.parameters(), 1.0)
    got = clip_grad_norm(list(b.parameters()), 1.0)
    assert torch.equal(want, got)
    assert (want > 1.0).item() == (scale > 1)
    assert all(torch.equal(x.grad, y.grad) for x, y in zip(a.parameters(), b.parameters(), strict=True))


def test_clip_grad_norm_without_grads_is_zero() -> None:
    assert clip_grad_norm([torch.zeros(3, requires_grad=True)], 1.0).item() == 0.0


def test_foreach_step_matches_adam_over_many_steps_and_keeps_state_dict() -> None:
    a = _net(2)
    b = copy.deepcopy(a)
    opt_a, opt_b = torch.optim.Adam(a.parameters(), lr=1e-3), torch.optim.Adam(b.parameters(), lr=1e-3)
    for step in range(30):
        _set_grads(a, 100 + step, 1e-2)
        _set_grads(b, 100 + step, 1e-2)
        opt_a.step()
        foreach_step(opt_b)
    assert _equal(a, b)
    sa, sb = opt_a.state_dict(), opt_b.state_dict()
    assert sa["param_groups"] == sb["param_groups"]
    assert sb["param_groups"][0]["foreach"] is None
    for k in sa["state"]:
        for field in ("step", "exp_avg", "exp_avg_sq"):
            assert torch.equal(sa["state"][k][field], sb["state"][k][field])


def test_polyak_matches_the_per_tensor_loop() -> None:
    target, source = _net(3), _net(4)
    ref = copy.deepcopy(target)
    with torch.no_grad():
        for pt, p in zip(ref.parameters(), source.parameters(), strict=True):
            pt.mul_(1.0 - 0.01).add_(p, alpha=0.01)
    polyak(target, source, 0.01)
    assert _equal(ref, target)
    polyak_params(list(ref.parameters()), list(source.parameters()), 0.3)
    assert not _equal(ref, target)
