"""Worked example of ``dbsope.parallel``: an open-loop policy rolled out in chunks of episodes [lo, hi) on any
executor (in-process, local processes, Dask), optionally each chunk a ``rollout_chunk`` cache artifact. Episode i
depends only on (seed, i) (``dbsope.envs.seeding``), so the concatenated result is bit-identical whatever the
chunking, the backend or the number of workers. The chunk's environment config must carry a finite ξ_β (resolve
it at the edge with ``dbsope.envs.core.resolved_reward(config, data_dir)``).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from dbsope.parallel import Executor, map_cached

if TYPE_CHECKING:
    from dbsope.data import Trajectories
    from dbsope.envs.core import FrequencyEnvConfig, PatternEnvConfig
    from dbsope.policy import Policy


def check_count(name: str, value: Any) -> int:
    """``value`` as a positive int, else a ValueError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return value


@dataclass(frozen=True)
class OpenLoopSpec:
    """An open-loop policy of ``dbsope.agents.open_loop`` as a config.

    ``kind="frequency"``: ``PeriodicFrequency(freq_hz)`` (eq. 12; 0 Hz is no stimulation) for a FrequencyEnv;
    ``kind="pattern"``: ``FixedPattern`` of the env's ``n_pulses`` evenly spaced pulses, score noise ``sigma``
    (eq. 2) for a PatternEnv.
    """

    kind: Literal["frequency", "pattern"] = "frequency"
    freq_hz: float = 0.0
    sigma: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in ("frequency", "pattern"):
            raise ValueError(f"OpenLoopSpec.kind must be 'frequency' or 'pattern', got {self.kind!r}")

    def build(self, env_config: FrequencyEnvConfig | PatternEnvConfig) -> Policy:
        from dbsope.agents.open_loop import FixedPattern, PeriodicFrequency, evenly_spaced_pattern
        from dbsope.envs.core import FrequencyEnvConfig, PatternEnvConfig

        if self.kind == "frequency":
            if not isinstance(env_config, FrequencyEnvConfig):
                raise TypeError(f"a 'frequency' policy needs a FrequencyEnvConfig, got {type(env_config).__name__}")
            return PeriodicFrequency(self.freq_hz, env_config.freqs_hz)
        if not isinstance(env_config, PatternEnvConfig):
            raise TypeError(f"a 'pattern' policy needs a PatternEnvConfig, got {type(env_config).__name__}")
        pattern = evenly_spaced_pattern(env_config.n_pulses, env_config.n_slots)
        return FixedPattern(pattern, n_pulses=env_config.n_pulses, sigma=self.sigma)


@dataclass(frozen=True)
class RolloutChunk:
    """Episodes [lo, hi) of run ``seed`` of an open-loop policy on ``env`` (``n_steps``: truncation, mdp.md §6)."""

    env: FrequencyEnvConfig | PatternEnvConfig
    policy: OpenLoopSpec
    seed: int
    lo: int
    hi: int
    n_steps: int | None = None
    batch_size: int = 8

    def __post_init__(self) -> None:
        if not 0 <= self.lo < self.hi:
            raise ValueError(f"a chunk needs 0 <= lo < hi, got lo={self.lo}, hi={self.hi}")
        check_count("batch_size", self.batch_size)

    @property
    def n_episodes(self) -> int:
        return self.hi - self.lo

    @property
    def brain_seconds(self) -> float:
        """Simulated brain-seconds of the chunk (warm-up included): the cost measure of the stage."""
        steps = self.env.horizon if self.n_steps is None else self.n_steps
        return self.n_episodes * (self.env.warmup_windows + steps) * self.env.window_ms / 1000.0


def run_rollout_chunk(chunk: RolloutChunk) -> Trajectories:
    """Roll out one chunk (``dbsope.envs.rollout`` with ``first_episode=lo``)."""
    from dbsope.envs.core import make_env
    from dbsope.envs.rollout import rollout

    env = make_env(chunk.env)
    return rollout(
        env,
        chunk.policy.build(chunk.env),
        chunk.n_episodes,
        seed=chunk.seed,
        batch_size=chunk.batch_size,
        n_steps=chunk.n_steps,
        first_episode=chunk.lo,
    )


def rollout_chunks(
    env: FrequencyEnvConfig | PatternEnvConfig,
    policy: OpenLoopSpec,
    n_episodes: int,
    *,
    seed: int,
    chunk_size: int,
    n_steps: int | None = None,
    batch_size: int = 8,
) -> list[RolloutChunk]:
    """Episodes 0..n_episodes-1 cut into consecutive chunks of at most ``chunk_size`` episodes."""
    check_count("n_episodes", n_episodes)
    check_count("chunk_size", chunk_size)
    n_chunks = math.ceil(n_episodes / chunk_size)
    return [
        RolloutChunk(env, policy, seed, k * chunk_size, min((k + 1) * chunk_size, n_episodes), n_steps, batch_size)
        for k in range(n_chunks)
    ]


ROLLOUT_CHUNK_KIND = "rollout_chunk"
TRAJECTORIES_FILE = "trajectories.npz"


def rollout_code_version(chunk: RolloutChunk) -> str:
    """The simulator's version (``dbsope.versions.simulated``): a changed simulator makes new chunk artifacts."""
    from dbsope import versions

    return versions.simulated(chunk.env.simulator, chunk.env.precision)


def produce_rollout_chunk(chunk: RolloutChunk, out: Path) -> dict[str, Any]:
    """``CachedTask`` producer: the chunk's Trajectories as ``trajectories.npz`` (+ sidecar)."""
    from dbsope.config import to_dict

    data = run_rollout_chunk(chunk)
    data.save(out / TRAJECTORIES_FILE, config=to_dict(chunk))
    return {"n_episodes": chunk.n_episodes, "brain_seconds": chunk.brain_seconds}


def parallel_rollout(
    executor: Executor,
    env: FrequencyEnvConfig | PatternEnvConfig,
    policy: OpenLoopSpec,
    n_episodes: int,
    *,
    seed: int,
    chunk_size: int,
    n_steps: int | None = None,
    batch_size: int = 8,
    cached: bool = False,
    fresh: bool = False,
    data_dir: str | os.PathLike[str] | None = None,
) -> Trajectories:
    """``rollout(make_env(env), policy, n_episodes, seed=seed)`` computed as chunk tasks on ``executor`` and
    concatenated in episode order; ``cached``: each chunk is a ``rollout_chunk`` cache artifact (resumable)."""
    from dbsope.data import Trajectories

    chunks = rollout_chunks(
        env, policy, n_episodes, seed=seed, chunk_size=chunk_size, n_steps=n_steps, batch_size=batch_size
    )
    cost = [c.brain_seconds for c in chunks]
    if not cached:
        return Trajectories.concatenate(
            executor.map(run_rollout_chunk, chunks, desc="rollout chunks", cost=cost, unit="brain-s")
        )
    arts = map_cached(
        executor,
        ROLLOUT_CHUNK_KIND,
        produce_rollout_chunk,
        chunks,
        fresh=fresh,
        data_dir=data_dir,
        code_version=rollout_code_version(chunks[0]),
        desc="rollout chunks",
        cost=cost,
        unit="brain-s",
    )
    return Trajectories.concatenate([Trajectories.load(a.file(TRAJECTORIES_FILE)) for a in arts])
