"""The seeded torch networks the neural estimators share (``fqe``, ``deis``): seed streams, :func:`make_mlp`, and
:class:`StackedMLP`, J networks of one shape trained side by side (issue 21: the 20 targets of an Experiment 5.1
cell fitted in one loop instead of 20).
"""

from __future__ import annotations

import copy

import numpy as np
import torch
from torch import nn

__all__ = ["StackedMLP", "make_mlp", "seed_streams", "target_streams"]


def seed_streams(seed: int | np.random.SeedSequence) -> tuple[torch.Generator, np.random.Generator]:
    """One seeded torch.Generator (init, minibatches) and one numpy Generator (policy sampling) from ``seed``."""
    ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(int(seed))
    torch_ss, np_ss = ss.spawn(2)
    g = torch.Generator().manual_seed(int(torch_ss.generate_state(1, np.uint64)[0] >> np.uint64(1)))
    return g, np.random.default_rng(np_ss)


def target_streams(seed: int, j: int) -> tuple[torch.Generator, np.random.Generator]:
    """Target ``j``'s own streams under ``seed``: :func:`seed_streams` of ``SeedSequence(seed, spawn_key=(j,))``,
    independent of how many targets are fitted together."""
    return seed_streams(np.random.SeedSequence(int(seed), spawn_key=(int(j),)))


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


class StackedMLP:
    """J ReLU MLPs of one shape (:func:`make_mlp`, network j initialised from ``generators[j]``, which it advances
    exactly as :func:`make_mlp` does) trained side by side: weights stacked along a leading target axis, every layer
    one batched product, computed for network j alike whatever J (bit for bit). Network j's gradient is that of its
    own loss when the J losses are summed, and Adam is per element, so a network's training does not depend on the
    others."""

    def __init__(self, n_in: int, hidden: tuple[int, ...], n_out: int, generators: list[torch.Generator]) -> None:
        if not generators:
            raise ValueError("generators must hold at least one torch.Generator")
        nets = [make_mlp(n_in, hidden, n_out, g) for g in generators]
        self.template = nets[0]
        linears = [[m for m in net if isinstance(m, nn.Linear)] for net in nets]
        layers = range(len(linears[0]))
        self.weights = [torch.stack([lin[i].weight.detach() for lin in linears]).requires_grad_() for i in layers]
        self.biases = [torch.stack([lin[i].bias.detach() for lin in linears]).requires_grad_() for i in layers]

    @property
    def n_networks(self) -> int:
        return int(self.weights[0].shape[0])

    @property
    def parameters(self) -> list[torch.Tensor]:
        return [t for pair in zip(self.weights, self.biases, strict=True) for t in pair]

    def first(self, x: torch.Tensor) -> torch.Tensor:
        """The first layer's pre-activations (J, B, hidden[0]) of a shared input (B, n_in) or of one input per
        network (J, B, n_in)."""
        w, b = self.weights[0], self.biases[0]
        if x.ndim == 2:
            J, H = w.shape[0], w.shape[1]
            return (x @ w.reshape(J * H, -1).T + b.reshape(-1)).reshape(len(x), J, H).transpose(0, 1)
        return torch.baddbmm(b[:, None, :], x, w.transpose(1, 2))

    def rest(self, h: torch.Tensor) -> torch.Tensor:
        """First-layer pre-activations (J, B, H) → outputs (J, B, n_out)."""
        for w, b in zip(self.weights[1:], self.biases[1:], strict=True):
            if w.shape[1] == 1:  # baddbmm takes another kernel for a one-column output of one network
                h = (torch.relu(h) * w).sum(-1, keepdim=True) + b[:, None, :]
            else:
                h = torch.baddbmm(b[:, None, :], torch.relu(h), w.transpose(1, 2))
        return h

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return self.rest(self.first(x))

    def module(self, j: int) -> nn.Sequential:
        """Network ``j`` as a plain ``nn.Sequential`` of :func:`make_mlp`'s shape."""
        net = copy.deepcopy(self.template)
        with torch.no_grad():
            for lin, w, b in zip([m for m in net if isinstance(m, nn.Linear)], self.weights, self.biases, strict=True):
                lin.weight.copy_(w[j])
                lin.bias.copy_(b[j])
        return net
