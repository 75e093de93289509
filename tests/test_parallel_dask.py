"""dbsope.parallel on a real Dask LocalCluster (2 worker processes × 1 thread), smoke size: results bit-identical
to in-process, and a worker killed mid-run does not change them (the scheduler reschedules its tasks; cached tasks
leave exactly one verified artifact each)."""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("distributed")

from dbsope import cache, parallel  # noqa: E402
from dbsope.agents import PeriodicFrequency  # noqa: E402
from dbsope.data import Trajectories  # noqa: E402
from dbsope.envs import FrequencyEnv, FrequencyEnvConfig, RewardConfig, rollout  # noqa: E402
from dbsope.experiments import parallel_rollout as pr  # noqa: E402
from dbsope.experiments.parallel_rollout import OpenLoopSpec, parallel_rollout  # noqa: E402
from dbsope.parallel import make_executor  # noqa: E402

REWARD = RewardConfig(xi_e=0.1, xi_beta_mv2=9.9)
ENV = FrequencyEnvConfig(window_ms=500.0, horizon=2, reward=REWARD)
SPEC = OpenLoopSpec("frequency", 135.0)
FIELDS = ("states", "actions", "rewards", "next_states", "behavior_logp", "policy_ids", "seeds")


def assert_same(a: Trajectories, b: Trajectories) -> None:
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


@pytest.fixture(scope="module")
def dask_executor() -> Iterator[parallel.DaskExecutor]:
    with make_executor("dask", workers=2) as ex:
        assert isinstance(ex, parallel.DaskExecutor)
        yield ex


@pytest.fixture(scope="module")
def reference() -> Trajectories:
    """6 episodes of seed 11 in one in-process batch."""
    return rollout(FrequencyEnv(ENV), PeriodicFrequency(135.0), 6, seed=11, batch_size=6)


def worker_settings(_: object) -> tuple[int, str | None]:
    return os.getpid(), os.environ.get("DBSOPE_THREADS")


def rollout_or_die(task: tuple[pr.RolloutChunk, str]) -> Trajectories:
    """Kills its own worker process the first time it runs with a marker path (the file records the attempt)."""
    chunk, marker = task
    if marker and not os.path.exists(marker):
        Path(marker).write_text(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)
    return pr.run_rollout_chunk(chunk)


@dataclass(frozen=True)
class DyingChunk:
    chunk: pr.RolloutChunk
    marker: str = ""


def produce_or_die(task: DyingChunk, out: Path) -> dict:
    """``produce_rollout_chunk`` that kills its worker mid-artifact (inside the cache's key lock) the first time."""
    chunk, marker = task.chunk, task.marker
    if marker and not os.path.exists(marker):
        Path(marker).write_text(str(os.getpid()))
        (out / "partial.bin").write_bytes(b"half-written")
        os.kill(os.getpid(), signal.SIGKILL)
    return pr.produce_rollout_chunk(chunk, out)


def test_dask_bit_identical_to_inprocess(dask_executor: parallel.DaskExecutor, reference: Trajectories) -> None:
    """2 Dask workers, chunks of 2 and of 1 episode: every array equal, bit for bit, to the in-process batch."""
    for chunk_size in (2, 1):
        got = parallel_rollout(dask_executor, ENV, SPEC, 6, seed=11, chunk_size=chunk_size, batch_size=3)
        assert_same(reference, got)
    settings = dask_executor.map(worker_settings, range(4))
    assert {threads for _, threads in settings} == {"1"}


def test_dask_killed_worker_same_results(
    dask_executor: parallel.DaskExecutor, reference: Trajectories, tmp_path: Path
) -> None:
    """Chunk [2, 4) kills its worker on its first attempt: the task is rescheduled, the results are unchanged."""
    marker = tmp_path / "killed"
    chunks = pr.rollout_chunks(ENV, SPEC, 6, seed=11, chunk_size=2)
    tasks = [(c, str(marker) if c.lo == 2 else "") for c in chunks]
    parts = dask_executor.map(rollout_or_die, tasks)
    assert marker.exists(), "the killing attempt did not run"
    assert_same(reference, Trajectories.concatenate(parts))


def test_dask_killed_worker_cached_one_artifact_each(
    dask_executor: parallel.DaskExecutor, reference: Trajectories, tmp_path: Path
) -> None:
    """A worker killed while writing an artifact: every chunk ends up stored once, verified, and equal to the
    in-process episodes; the killed attempt's staging directory is all that is left (``clean_tmp`` removes it)."""
    marker = tmp_path / "killed"
    chunks = pr.rollout_chunks(ENV, SPEC, 6, seed=11, chunk_size=3)
    configs = [DyingChunk(c, str(marker) if c.lo == 3 else "") for c in chunks]
    arts = parallel.map_cached(dask_executor, "rollout_chunk_test", produce_or_die, configs)
    assert marker.exists(), "the killing attempt did not run"
    store = cache.Cache()
    assert len(store.manifest()["artifacts"]) == 2
    assert [a.files for a in arts] == [["trajectories.npz", "trajectories.npz.json"]] * 2
    store.clean_tmp()
    assert store.verify() == []
    got = Trajectories.concatenate([Trajectories.load(a.file("trajectories.npz")) for a in arts])
    assert_same(reference, got)
    # the rerun loads everything: the same keys, nothing submitted
    again = parallel.map_cached(dask_executor, "rollout_chunk_test", produce_or_die, configs)
    assert [a.key for a in again] == [a.key for a in arts]


def test_dask_external_scheduler(dask_executor: parallel.DaskExecutor, reference: Trajectories) -> None:
    """A second executor on the running cluster's address computes the same; closing it leaves the cluster up."""
    address = dask_executor.client.scheduler.address
    chunks = pr.rollout_chunks(ENV, SPEC, 2, seed=11, chunk_size=1)
    with make_executor("dask", scheduler=address) as ex:
        assert ex.workers >= 1  # a snapshot: a killed worker of the tests above may still be restarting
        parts = ex.map(pr.run_rollout_chunk, chunks)
    assert_same(reference.select(slice(0, 2)), Trajectories.concatenate(parts))
    assert dask_executor.map(abs, [-3]) == [3]


def fail_on_three(x: int) -> int:
    if x == 3:
        raise ValueError("task 3 fails")
    return x


def test_dask_task_error_raised(dask_executor: parallel.DaskExecutor) -> None:
    with pytest.raises(ValueError, match="task 3 fails"):
        dask_executor.map(fail_on_three, range(5))
    assert dask_executor.map(fail_on_three, [1, 2]) == [1, 2]


def kill_self(x: int) -> int:
    os.kill(os.getpid(), signal.SIGKILL)
    return x


def test_dask_lost_task_error_after_allowed_failures() -> None:
    """retries=0 on a 1-worker LocalCluster: the first worker death gives up with LostTaskError."""
    with make_executor("dask", workers=1, retries=0) as ex, pytest.raises(parallel.LostTaskError, match="retries=0"):
        ex.map(kill_self, [1])


def test_dask_unreachable_scheduler() -> None:
    with pytest.raises(ConnectionError, match="cannot reach the Dask scheduler at 'tcp://127.0.0.1:9'"):
        parallel.DaskExecutor(scheduler="tcp://127.0.0.1:9", connect_timeout_s=1.0)
