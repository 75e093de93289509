"""dbsope.parallel: in-process and local-process backends give bit-identical results, cache-aware tasks compute
once and resume, lost workers are retried, bad input is refused. Smoke sizes: 500-ms windows, 2 steps, on the real
simulator (the compiled kernel)."""

from __future__ import annotations

import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from dbsope import cache, parallel
from dbsope.agents import FixedPattern, PeriodicFrequency, evenly_spaced_pattern
from dbsope.data import Trajectories
from dbsope.envs import FrequencyEnv, FrequencyEnvConfig, PatternEnv, PatternEnvConfig, RewardConfig, rollout
from dbsope.experiments import parallel_rollout as pr
from dbsope.experiments.parallel_rollout import OpenLoopSpec, parallel_rollout
from dbsope.parallel import make_executor

REWARD = RewardConfig(xi_e=0.1, xi_beta_mv2=9.9)
FREQ_ENV = FrequencyEnvConfig(window_ms=500.0, horizon=2, reward=REWARD)
PATTERN_ENV = PatternEnvConfig(window_ms=500.0, horizon=2, n_pulses=20, reward=REWARD)
FIELDS = ("states", "actions", "rewards", "next_states", "behavior_logp", "policy_ids", "seeds")


def assert_same(a: Trajectories, b: Trajectories) -> None:
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    if a.env_actions is None:
        assert b.env_actions is None
    else:
        np.testing.assert_array_equal(a.env_actions, b.env_actions, err_msg="env_actions")
    assert (a.gamma, a.kind) == (b.gamma, b.kind)


@pytest.fixture(scope="module")
def references() -> dict[str, Trajectories]:
    """One plain in-process rollout per env: 5 episodes of seed 3 in one batch."""
    freq = rollout(FrequencyEnv(FREQ_ENV), PeriodicFrequency(135.0), 5, seed=3, batch_size=5)
    pattern = rollout(
        PatternEnv(PATTERN_ENV),
        FixedPattern(evenly_spaced_pattern(20, 50), n_pulses=20, sigma=0.3),
        4,
        seed=3,
        batch_size=4,
    )
    return {"frequency": freq, "pattern": pattern}


# ---------------------------------------------------------------------------------------------------- helpers
def square(x: int) -> int:
    return x * x


def thread_setting(_: object) -> str | None:
    return os.environ.get("DBSOPE_THREADS")


def fail_on_three(x: int) -> int:
    if x == 3:
        raise ValueError("task 3 fails")
    return x


def die_once(task: tuple[int, str]) -> int:
    """Kills its own worker process the first time it runs (a marker file records the attempt)."""
    x, marker = task
    if marker and not os.path.exists(marker):
        Path(marker).write_text("killed")
        os.kill(os.getpid(), signal.SIGKILL)
    return x * 10


def die_always(x: int) -> int:
    os.kill(os.getpid(), signal.SIGKILL)
    return x


@dataclass(frozen=True)
class CountedConfig:
    x: int
    log: str
    sleep_s: float = 0.0
    fail: bool = False


def produce_counted(cfg: CountedConfig, out: Path) -> dict[str, int]:
    """Writes x² as an artifact and appends a line to ``cfg.log`` per computation."""
    with open(cfg.log, "a") as f:
        f.write(f"{cfg.x}\n")
    time.sleep(cfg.sleep_s)
    if cfg.fail:
        raise RuntimeError(f"producer for x={cfg.x} fails")
    cache.save_arrays(out / "y.npz", {"y": np.array([cfg.x * cfg.x])})
    return {"x": cfg.x}


def computed(log: Path) -> list[int]:
    return [int(s) for s in log.read_text().split()] if log.exists() else []


# ---------------------------------------------------------------------------------------------------- bit identity
def test_inprocess_chunked_equals_plain_rollout(references: dict[str, Trajectories]) -> None:
    with make_executor("inprocess") as ex:
        for chunk_size in (1, 3):
            got = parallel_rollout(
                ex, FREQ_ENV, OpenLoopSpec("frequency", 135.0), 5, seed=3, chunk_size=chunk_size, batch_size=2
            )
            assert_same(references["frequency"], got)
    assert len(np.unique(references["frequency"].seeds)) == 5
    assert not np.array_equal(references["frequency"].states[0], references["frequency"].states[1])


def test_processes_bit_identical_to_inprocess(
    references: dict[str, Trajectories], monkeypatch: pytest.MonkeyPatch
) -> None:
    """2 spawned workers, chunks of 2 episodes: every array equal, bit for bit, to the single in-process batch;
    the workers run the kernel on 1 thread whatever the parent's DBSOPE_THREADS."""
    monkeypatch.setenv("DBSOPE_THREADS", "2")
    with make_executor("processes", workers=2) as ex:
        freq = parallel_rollout(ex, FREQ_ENV, OpenLoopSpec("frequency", 135.0), 5, seed=3, chunk_size=2)
        pattern = parallel_rollout(ex, PATTERN_ENV, OpenLoopSpec("pattern", sigma=0.3), 4, seed=3, chunk_size=1)
        assert ex.map(thread_setting, [0, 1]) == ["1", "1"]
    assert_same(references["frequency"], freq)
    assert_same(references["pattern"], pattern)


def test_different_seed_different_episodes(references: dict[str, Trajectories]) -> None:
    with make_executor("inprocess") as ex:
        other = parallel_rollout(ex, FREQ_ENV, OpenLoopSpec("frequency", 135.0), 2, seed=4, chunk_size=2)
    assert not np.array_equal(other.seeds, references["frequency"].seeds[:2])
    assert not np.array_equal(other.states, references["frequency"].states[:2])


def test_map_keeps_task_order_and_raises_task_errors() -> None:
    with make_executor("processes", workers=2) as ex:
        assert ex.map(square, range(7)) == [x * x for x in range(7)]
        with pytest.raises(ValueError, match="task 3 fails"):
            ex.map(fail_on_three, range(6))
        assert ex.map(square, [4]) == [16]  # the executor is still usable after a failed map
        assert ex.map(square, []) == []
    with pytest.raises(RuntimeError, match="is closed"):
        ex.map(square, [1])
    with make_executor("inprocess") as ex, pytest.raises(ValueError, match="task 3 fails"):
        ex.map(fail_on_three, range(6))


def test_inprocess_threads_set_and_restored(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DBSOPE_THREADS", "7")
    assert make_executor("inprocess", n_threads=None).map(thread_setting, [0]) == ["7"]
    assert make_executor("inprocess", n_threads=1).map(thread_setting, [0]) == ["1"]
    assert os.environ["DBSOPE_THREADS"] == "7"


def test_progress_in_cost_units(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv("DBSOPE_QUIET", "0")
    monkeypatch.delenv("TQDM_DISABLE", raising=False)
    assert make_executor("inprocess").map(square, [1, 2, 3], desc="sim", cost=[0.5, 1.0, 1.5], unit="brain-s") == [
        1,
        4,
        9,
    ]
    err = capsys.readouterr().err
    assert "sim" in err and "3.0/3.0" in err and "brain-s" in err, err
    with pytest.raises(ValueError, match="cost must give one number per task"):
        make_executor("inprocess").map(square, [1, 2], cost=[1.0])


def test_forkserver_start_method() -> None:
    with make_executor("processes", workers=1, start_method="forkserver") as ex:
        assert ex.map(square, [3, 4]) == [9, 16]


# ---------------------------------------------------------------------------------------------------- retries
def test_killed_worker_is_retried_with_same_results(tmp_path: Path) -> None:
    tasks = [(x, str(tmp_path / "marker") if x == 2 else "") for x in range(5)]
    with make_executor("processes", workers=2, retries=2) as ex:
        with pytest.warns(RuntimeWarning, match="a worker died"):
            got = ex.map(die_once, tasks)
        assert ex.lost_tasks >= 1
    assert got == [0, 10, 20, 30, 40]
    assert (tmp_path / "marker").read_text() == "killed"


def test_always_dying_task_gives_up_after_retries() -> None:
    with make_executor("processes", workers=1, retries=1) as ex:
        with pytest.warns(RuntimeWarning), pytest.raises(parallel.LostTaskError, match="retries=1"):
            ex.map(die_always, [1])


# ---------------------------------------------------------------------------------------------------- cached tasks
def test_cached_task_computes_once_then_loads(tmp_path: Path) -> None:
    log = tmp_path / "log.txt"
    configs = [CountedConfig(x, str(log)) for x in range(3)]
    with make_executor("inprocess") as ex:
        first = parallel.map_cached(ex, "counted", produce_counted, configs)
        second = parallel.map_cached(ex, "counted", produce_counted, configs)
        assert computed(log) == [0, 1, 2]
        assert [int(a.arrays("y.npz")["y"][0]) for a in second] == [0, 1, 4]
        assert [a.key for a in first] == [a.key for a in second]
        parallel.map_cached(ex, "counted", produce_counted, configs[:1], fresh=True)
    assert computed(log) == [0, 1, 2, 0]
    ref = parallel.run_cached(parallel.CachedTask("counted", configs[1], produce_counted, str(cache.Cache().root)))
    assert ref.computed is False and ref.load().key == first[1].key
    assert cache.verify() == []


def test_repeated_config_submitted_once(tmp_path: Path) -> None:
    log = tmp_path / "log.txt"
    configs = [CountedConfig(x, str(log)) for x in (1, 2, 1, 1)]
    with make_executor("inprocess") as ex:
        arts = parallel.map_cached(ex, "counted", produce_counted, configs, fresh=True)
    assert computed(log) == [1, 2]
    assert [int(a.arrays("y.npz")["y"][0]) for a in arts] == [1, 4, 1, 1]


def test_racing_workers_make_one_artifact(tmp_path: Path) -> None:
    """The same key submitted twice to 2 workers at once: computed once (the key's lock), one artifact."""
    log = tmp_path / "log.txt"
    cfg = CountedConfig(5, str(log), sleep_s=0.5)
    root = str(cache.Cache().root)
    tasks = [parallel.CachedTask("counted", cfg, produce_counted, root)] * 2
    with make_executor("processes", workers=2) as ex:
        refs = ex.map(parallel.run_cached, tasks)
    assert computed(log) == [5]
    assert sorted(r.computed for r in refs) == [False, True]
    assert refs[0].key == refs[1].key
    assert len(cache.Cache().manifest()["artifacts"]) == 1
    assert cache.verify() == []


def test_interrupted_run_resumes_from_saved(tmp_path: Path) -> None:
    """A run that fails at task 2 keeps tasks 0 and 1; the rerun computes only 2 and 3."""
    log = tmp_path / "log.txt"
    broken = [CountedConfig(x, str(log), fail=(x == 2)) for x in range(4)]
    with make_executor("inprocess") as ex:
        with pytest.raises(RuntimeError, match="x=2 fails"):
            parallel.map_cached(ex, "counted", produce_counted, broken)
        assert computed(log) == [0, 1, 2]
        fixed = [CountedConfig(x, str(log)) for x in range(4)]
        arts = parallel.map_cached(ex, "counted", produce_counted, fixed)
    assert computed(log) == [0, 1, 2, 2, 3]  # 0 and 1 were saved before the failure: loaded, not recomputed
    with make_executor("inprocess") as ex:
        parallel.map_cached(ex, "counted", produce_counted, fixed)
    assert computed(log) == [0, 1, 2, 2, 3]
    assert [int(a.arrays("y.npz")["y"][0]) for a in arts] == [0, 1, 4, 9]
    assert cache.verify() == []


def test_corrupt_artifact_is_an_error_not_a_recompute(tmp_path: Path) -> None:
    log = tmp_path / "log.txt"
    cfg = CountedConfig(3, str(log))
    with make_executor("inprocess") as ex:
        (art,) = parallel.map_cached(ex, "counted", produce_counted, [cfg])
        art.file("y.npz").write_bytes(b"garbage")
        assert cache.verify() != []
        with pytest.raises(cache.ArtifactChecksumError, match=r"y\.npz: sha256"):
            parallel.map_cached(ex, "counted", produce_counted, [cfg])
        assert computed(log) == [3]
        (again,) = parallel.map_cached(ex, "counted", produce_counted, [cfg], fresh=True)  # the explicit repair
    assert computed(log) == [3, 3]
    assert int(again.arrays("y.npz")["y"][0]) == 9
    assert cache.verify() == []


def test_cached_rollout_equals_plain_and_loads(references: dict[str, Trajectories]) -> None:
    with make_executor("inprocess") as ex:
        got = parallel_rollout(ex, FREQ_ENV, OpenLoopSpec("frequency", 135.0), 5, seed=3, chunk_size=2, cached=True)
        n_artifacts = len(cache.Cache().manifest()["artifacts"])
        again = parallel_rollout(ex, FREQ_ENV, OpenLoopSpec("frequency", 135.0), 5, seed=3, chunk_size=2, cached=True)
    assert n_artifacts == 3
    assert len(cache.Cache().manifest()["artifacts"]) == 3
    assert_same(references["frequency"], got)
    assert_same(references["frequency"], again)


# ---------------------------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"backend": "threads"}, "backend must be one of"),
        ({"backend": "processes", "workers": 0}, "workers must be an integer >= 1"),
        ({"backend": "processes", "workers": True}, "workers must be an integer"),
        ({"backend": "processes", "workers": "2"}, "workers must be an integer"),
        ({"backend": "inprocess", "workers": 2}, "workers must be 1 or None"),
        ({"backend": "processes", "scheduler": "tcp://h:8786"}, "needs backend='dask'"),
        ({"backend": "dask", "scheduler": "tcp://h:8786", "workers": 2}, "pass workers=None"),
        ({"backend": "dask", "scheduler": ""}, "scheduler must be a Dask scheduler address"),
        ({"backend": "processes", "retries": -1}, "retries must be an integer >= 0"),
        ({"backend": "processes", "n_threads": 0}, "n_threads must be an integer >= 1"),
        ({"backend": "processes", "start_method": "fork"}, "start_method must be one of"),
    ],
)
def test_bad_executor_arguments(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make_executor(**kwargs)


def test_unpicklable_task_refused() -> None:
    with make_executor("processes", workers=1) as ex:
        with pytest.raises(TypeError, match="fn must be picklable"):
            ex.map(lambda x: x, [1])
        with pytest.raises(TypeError, match="task 1 must be picklable"):
            ex.map(square, [1, lambda: 2])
    with pytest.raises(TypeError, match="fn must be callable"):
        make_executor("inprocess").map(3, [1])  # type: ignore[arg-type]


def test_bad_chunks_and_specs() -> None:
    spec = OpenLoopSpec("frequency", 135.0)
    with pytest.raises(ValueError, match="chunk_size must be an integer >= 1"):
        pr.rollout_chunks(FREQ_ENV, spec, 4, seed=0, chunk_size=0)
    with pytest.raises(ValueError, match="n_episodes must be an integer >= 1"):
        pr.rollout_chunks(FREQ_ENV, spec, 0, seed=0, chunk_size=2)
    with pytest.raises(ValueError, match="0 <= lo < hi"):
        pr.RolloutChunk(FREQ_ENV, spec, 0, 3, 3)
    with pytest.raises(ValueError, match="kind must be 'frequency' or 'pattern'"):
        OpenLoopSpec("periodic")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="needs a PatternEnvConfig"):
        OpenLoopSpec("pattern").build(FREQ_ENV)
    chunks = pr.rollout_chunks(FREQ_ENV, spec, 5, seed=0, chunk_size=2)
    assert [(c.lo, c.hi) for c in chunks] == [(0, 2), (2, 4), (4, 5)]
    assert chunks[0].brain_seconds == 2 * 3 * 0.5
