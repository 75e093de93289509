"""Bad input (issue 18): one table of hostile inputs to the command line and the API. Each must give a clear error
naming the parameter: on the CLI a non-zero exit (2 for a usage error) with the name in the message and no
"Traceback" on stderr; in the API a ``ValueError``/``TypeError`` whose message names it. None may hang, and none
may be silently accepted.

Categories follow the issue: ``hang`` (sizes beyond the machine), ``silent`` (silently wrong), ``traceback`` (raw
tracebacks or wrong names), ``integrity`` (malformed cache files, non-notebook files) and ``control`` (inputs that
were already refused clearly, kept so a regression shows).

``python tests/test_bad_input.py [--root CHECKOUT]`` runs the whole table, each probe in its own subprocess (in
CHECKOUT, default this one) with a time and memory limit, and prints how many give clear errors, unclear errors,
tracebacks, hangs and silent acceptance (the counts of the closing note).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SECRET = "TOPSECRET-4711"
pytestmark = pytest.mark.timeout(600)


@dataclass(frozen=True)
class Probe:
    """``argv`` (after ``python -m``) for a CLI probe, or ``code`` (statements after ``PRELUDE``) for an API probe.

    ``name``: text the error must contain (the parameter); ``rc``: the CLI exit code expected; ``files``: files
    (relative path → content) written into a fresh temporary directory substituted for ``{tmp}``; ``absent``: text
    that must not appear in the output; ``env``: extra environment variables."""

    id: str
    category: str
    name: str
    argv: tuple[str, ...] = ()
    code: str = ""
    rc: int = 2
    files: dict[str, str] = field(default_factory=dict)
    absent: str = ""
    env: dict[str, str] = field(default_factory=dict)
    raises: tuple[str, ...] = ("ValueError", "TypeError")
    """API: the exception classes (any in the raised one's MRO) that count as the clear error."""


PRELUDE = """
import numpy as np
from pathlib import Path
from dbsope import cache, parallel
from dbsope.bgm import BrainBatch
from dbsope.config import environ
from dbsope.envs.core import FrequencyEnv, FrequencyEnvConfig, PatternEnvConfig
from dbsope.envs.rewards import RewardConfig
from dbsope.ope import importance as imp
nan, inf = float("nan"), float("inf")
R, LP = np.ones((2, 3)), np.log(np.full((2, 3), 0.5))
REWARD = RewardConfig(xi_beta_mv2=5.0)

def gym(kind, action=None, **reset):
    from dbsope.envs import gym_envs
    env = (gym_envs.PatternGymEnv if kind == "pattern" else gym_envs.FrequencyGymEnv)(
        simulator="synthetic", reward={"xi_beta_mv2": 5.0})
    env.reset(**(reset or {"options": {"brain_seed": 0}}))
    return env.step(action) if action is not None else env
"""

SIM = ("dbsope.cli", "simulate", "--condition", "pd", "--duration-ms", "10")
BENCH = ("dbsope.experiments.ope_benchmark", "--problem", "frequency", "--profile", "smoke", "--data-dir", "{tmp}")
FAST_DASK = {"DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT": "1s"}
ONE = 'BrainBatch.from_seed("pd", seed=0, n_brains=1)'

CLI: list[Probe] = [
    # hangs: sizes beyond the machine
    Probe("simulate --brains 1e9", "hang", "brains", (*SIM, "--brains", "1000000000")),
    Probe("simulate --duration-ms 1e12", "hang", "duration_ms", (*SIM, "--duration-ms", "1e12")),
    Probe("simulate --duration-ms 1e300", "hang", "duration_ms", (*SIM, "--duration-ms", "1e300")),
    # raw tracebacks or wrong names
    Probe("simulate --seed -1", "traceback", "--seed", (*SIM, "--seed", "-1")),
    Probe("simulate --duration-ms 0.001", "traceback", "--duration-ms", (*SIM, "--duration-ms", "0.001")),
    Probe("simulate --threads 0", "traceback", "--threads", (*SIM, "--threads", "0")),
    Probe("simulate --threads abc", "traceback", "--threads", (*SIM, "--threads", "abc")),
    Probe("simulate --threads 100000", "traceback", "--threads", (*SIM, "--threads", "100000")),
    Probe("DBSOPE_THREADS=abc simulate", "traceback", "DBSOPE_THREADS", SIM, env={"DBSOPE_THREADS": "abc"}),
    Probe("DBSOPE_THREADS=-3 simulate", "traceback", "DBSOPE_THREADS", SIM, env={"DBSOPE_THREADS": "-3"}),
    Probe(
        "reproduce --scheduler unreachable",
        "traceback",
        "scheduler",
        ("dbsope.cli", "reproduce", "--profile", "smoke", "--data-dir", "{tmp}", "--scheduler", "tcp://127.0.0.1:9"),
        rc=1,
        env=FAST_DASK,
    ),
    Probe("ope_benchmark --workers 0", "traceback", "workers", (*BENCH, "--backend", "processes", "--workers", "0")),
    Probe("ope_benchmark --workers 2 in-process", "traceback", "workers", (*BENCH, "--workers", "2")),
    Probe("ope_benchmark --n-threads 0", "traceback", "n_threads", (*BENCH, "--n-threads", "0")),
    Probe("ope_benchmark --batch-size 0", "traceback", "--batch-size", (*BENCH, "--batch-size", "0")),
    Probe("ope_benchmark -p nosuch=1", "traceback", "nosuch", (*BENCH, "-p", "nosuch=1")),
    Probe("ope_benchmark -p gt_tolerance=-1", "traceback", "gt_tolerance", (*BENCH, "-p", "gt_tolerance=-1")),
    Probe("ope_benchmark -p data_sizes=[0]", "traceback", "data_sizes", (*BENCH, "-p", "data_sizes=[0]")),
    Probe(
        "ope_benchmark --scheduler unreachable",
        "traceback",
        "scheduler",
        (*BENCH, "--backend", "dask", "--scheduler", "tcp://127.0.0.1:9"),
        rc=1,
        env=FAST_DASK,
    ),
    Probe(
        "notebook fig02 -p warmup_ms=0",
        "traceback",
        "warmup_ms",
        (
            "dbsope.cli",
            "notebook",
            "fig02_neuron_activity",
            "-p",
            "warmup_ms=0.0",
            "--data-dir",
            "{tmp}/data",
            "--figures-dir",
            "{tmp}/figs",
        ),
        rc=1,
    ),
    # integrity and no echo
    Probe(
        "notebook PATH of a text file",
        "integrity",
        "secret.txt",
        ("dbsope.cli", "notebook", "{tmp}/secret.txt"),
        files={"secret.txt": f"{SECRET}\nline 2\n"},
        absent=SECRET,
    ),
    Probe(
        "notebook PATH of JSON that is no notebook",
        "integrity",
        "bad.ipynb",
        ("dbsope.cli", "notebook", "{tmp}/bad.ipynb"),
        files={"bad.ipynb": json.dumps({"key": SECRET})},
        absent=SECRET,
    ),
    Probe(
        "cache verify, MANIFEST []",
        "integrity",
        "MANIFEST.json",
        ("dbsope.cli", "cache", "verify", "--data-dir", "{tmp}"),
        rc=1,
        files={"MANIFEST.json": "[]"},
    ),
    Probe(
        "cache verify, MANIFEST invalid JSON",
        "integrity",
        "MANIFEST.json",
        ("dbsope.cli", "cache", "verify", "--data-dir", "{tmp}"),
        rc=1,
        files={"MANIFEST.json": '{"art'},
    ),
    Probe(
        "cache verify, no data dir",
        "integrity",
        "nope",
        ("dbsope.cli", "cache", "verify", "--data-dir", "{tmp}/nope"),
        rc=1,
    ),
    Probe(
        "cache verify, data dir is a file",
        "integrity",
        "afile",
        ("dbsope.cli", "cache", "verify", "--data-dir", "{tmp}/afile"),
        rc=1,
        files={"afile": "x"},
    ),
    # already clear
    Probe("simulate --duration-ms nan", "control", "--duration-ms", (*SIM, "--duration-ms", "nan")),
    Probe("simulate --brains 0", "control", "--brains", (*SIM, "--brains", "0")),
    Probe("simulate --brains 1.5", "control", "--brains", (*SIM, "--brains", "1.5")),
    Probe("simulate --dbs-hz 1200", "control", "--dbs-hz", (*SIM, "--dbs-hz", "1200")),
    Probe(
        "simulate --condition x",
        "control",
        "--condition",
        ("dbsope.cli", "simulate", "--condition", "x", "--duration-ms", "10"),
    ),
    Probe("figures --only nosuch", "control", "nosuch", ("dbsope.cli", "figures", "--only", "nosuch")),
    Probe(
        "notebook -p nosuch=1",
        "control",
        "nosuch",
        ("dbsope.cli", "notebook", "fig02_neuron_activity", "-p", "nosuch=1"),
    ),
    Probe("notebook nosuch", "control", "nosuch", ("dbsope.cli", "notebook", "nosuch")),
    Probe("ope_benchmark --problem x", "control", "--problem", ("dbsope.experiments.ope_benchmark", "--problem", "x")),
]

API: list[Probe] = [
    # hangs
    Probe("from_seed(n_brains=1e9)", "hang", "n_brains", code='BrainBatch.from_seed("pd", seed=0, n_brains=10**9)'),
    Probe("run(1e12)", "hang", "duration_ms", code=f"{ONE}.run(1e12)"),
    Probe("run(1e300)", "hang", "duration_ms", code=f"{ONE}.run(1e300)"),
    # silently wrong
    Probe("PatternGymEnv.step(NaN scores)", "silent", "action", code='gym("pattern", np.full(200, nan))'),
    Probe("PatternGymEnv.step(scores 5)", "silent", "action", code='gym("pattern", np.full(200, 5.0))'),
    Probe("PatternGymEnv.step(scores -1)", "silent", "action", code='gym("pattern", -np.ones(200))'),
    Probe("FrequencyGymEnv.step(2.7)", "silent", "action", code='gym("frequency", 2.7)'),
    Probe("FrequencyGymEnv.step(True)", "silent", "action", code='gym("frequency", True)'),
    Probe("gym reset brain_seed=1.5", "silent", "brain_seed", code='gym("pattern", options={"brain_seed": 1.5})'),
    Probe("from_seed(seed=None)", "silent", "seed", code='BrainBatch.from_seed("pd", seed=None, n_brains=1)'),
    Probe("BrainBatch(brain_seeds=[1.5])", "silent", "brain_seeds", code='BrainBatch("pd", [1.5])'),
    Probe(
        "FrequencyEnvConfig(cost_per_hz=nan)",
        "silent",
        "cost_per_hz",
        code="FrequencyEnvConfig(cost_per_hz=nan, reward=REWARD)",
    ),
    Probe(
        "FrequencyEnvConfig(cost_per_hz=-1)",
        "silent",
        "cost_per_hz",
        code="FrequencyEnvConfig(cost_per_hz=-1.0, reward=REWARD)",
    ),
    Probe("RewardConfig(xi_e=nan)", "silent", "xi_e", code="RewardConfig(xi_e=nan)"),
    Probe("RewardConfig(xi_beta_mv2=inf)", "silent", "xi_beta_mv2", code="RewardConfig(xi_beta_mv2=inf)"),
    Probe("RewardConfig(xi_beta_mv2=-1)", "silent", "xi_beta_mv2", code="RewardConfig(xi_beta_mv2=-1.0)"),
    Probe("RewardConfig(r_a=inf)", "silent", "r_a", code="RewardConfig(r_a=inf)"),
    Probe(
        "env.reset([1.7, 2.2])",
        "silent",
        "seeds",
        code='FrequencyEnv(FrequencyEnvConfig(simulator="synthetic", reward=REWARD)).reset([1.7, 2.2])',
    ),
    Probe(
        "env.reset([-1])",
        "silent",
        "seeds",
        code='FrequencyEnv(FrequencyEnvConfig(simulator="synthetic", reward=REWARD)).reset([-1])',
    ),
    Probe(
        "duplicate pulse onsets",
        "silent",
        "pulse_onsets_ms",
        code=f"{ONE}.run(10.0, pulse_onsets_ms=[np.array([1.0, 1.0])])",
    ),
    Probe(
        "pulse onsets within one step",
        "silent",
        "pulse_onsets_ms",
        code=f"{ONE}.run(10.0, pulse_onsets_ms=[np.array([1.0, 1.004])])",
    ),
    Probe("pdis(target_logp > 0)", "silent", "target_logp", code="imp.pdis(R, LP, np.full((2, 3), 2.0), 0.5)"),
    Probe("tis(target_logp 400)", "silent", "target_logp", code="imp.tis(R, LP, np.full((2, 3), 400.0), 0.5)"),
    Probe("pdwis(behavior_logp > 0)", "silent", "behavior_logp", code="imp.pdwis(R, LP + 1.0, LP, 0.5)"),
    Probe("FrequencyEnvConfig(gamma=5)", "silent", "gamma", code="FrequencyEnvConfig(gamma=5.0)"),
    Probe("FrequencyEnvConfig(gamma=nan)", "silent", "gamma", code="FrequencyEnvConfig(gamma=nan)"),
    Probe("PatternEnvConfig(gamma=-0.1)", "silent", "gamma", code="PatternEnvConfig(gamma=-0.1)"),
    Probe("FrequencyEnvConfig(freqs_hz=(2000,))", "silent", "freqs_hz", code="FrequencyEnvConfig(freqs_hz=(2000.0,))"),
    Probe("FrequencyEnvConfig(freqs_hz=(nan,))", "silent", "freqs_hz", code="FrequencyEnvConfig(freqs_hz=(nan,))"),
    Probe("FrequencyEnvConfig(horizon=2.5)", "silent", "horizon", code="FrequencyEnvConfig(horizon=2.5)"),
    Probe("FrequencyEnvConfig(n_threads=0)", "silent", "n_threads", code="FrequencyEnvConfig(n_threads=0)"),
    # raw tracebacks or wrong names
    Probe("run(nan)", "traceback", "duration_ms", code=f"{ONE}.run(nan)"),
    Probe("run(0.001)", "traceback", "duration_ms", code=f"{ONE}.run(0.001)"),
    Probe("from_seed(seed=-1)", "traceback", "seed", code='BrainBatch.from_seed("pd", seed=-1, n_brains=1)'),
    Probe("from_seed(seed=1.5)", "traceback", "seed", code='BrainBatch.from_seed("pd", seed=1.5, n_brains=1)'),
    Probe(
        "DBSOPE_THREADS=abc run",
        "traceback",
        "DBSOPE_THREADS",
        code=f'with environ({{"DBSOPE_THREADS": "abc"}}):\n    {ONE}.run(10.0)',
    ),
    Probe("PatternEnvConfig(window_ms=nan)", "traceback", "window_ms", code="PatternEnvConfig(window_ms=nan)"),
    Probe("pdis(gamma='abc')", "traceback", "gamma", code='imp.pdis(R, LP, LP, "abc")'),
    Probe(
        "fig02 warmup_ms=0",
        "traceback",
        "warmup_ms",
        code="from dbsope.experiments.neuron_activity import NeuronActivityConfig, simulate_neuron_activity\n"
        "simulate_neuron_activity(NeuronActivityConfig(duration_ms=50.0, warmup_ms=0.0))",
    ),
    Probe(
        "metric_tables, wrong shape",
        "traceback",
        "pdwis",
        code="from dbsope.experiments.ope_benchmark import metric_tables\n"
        "metric_tables(np.arange(4.0), {'pdwis': np.zeros((2, 1, 3))}, [10], 10, np.random.default_rng(0))",
    ),
    Probe(
        "get_or_compute, MANIFEST []",
        "integrity",
        "MANIFEST.json",
        raises=("CacheError",),
        code='import tempfile\nd = Path(tempfile.mkdtemp())\n(d / "MANIFEST.json").write_text("[]")\n'
        'cache.get_or_compute("k", {"a": 1}, lambda out: (out / "f.txt").write_text("x") and None, data_dir=d)',
    ),
    Probe(
        "load, MANIFEST entry dropped",
        "integrity",
        "MANIFEST",
        raises=("CacheError",),
        code="import tempfile\nd = Path(tempfile.mkdtemp())\n"
        'cache.get_or_compute("k", {"a": 1}, lambda out: (out / "f.txt").write_text("x") and None, data_dir=d)\n'
        '(d / "MANIFEST.json").write_text(\'{"format": 1, "artifacts": {}}\')\ncache.load("k", {"a": 1}, data_dir=d)',
    ),
    Probe(
        "map_cached, corrupted artifact",
        "integrity",
        "f.txt",
        raises=("ChecksumError",),
        code="import tempfile\nd = Path(tempfile.mkdtemp())\n"
        'art = cache.get_or_compute("k", {"a": 1}, lambda out: (out / "f.txt").write_text("x") and None, data_dir=d)\n'
        '(art.path / "f.txt").write_text("y")\n'
        'with parallel.make_executor("inprocess") as ex:\n'
        '    parallel.map_cached(ex, "k", print, [{"a": 1}], data_dir=d)',
    ),
    # already clear
    Probe("from_seed(n_brains=0)", "control", "n_brains", code='BrainBatch.from_seed("pd", seed=0, n_brains=0)'),
    Probe("run(dbs_hz=1000)", "control", "dbs_hz", code=f"{ONE}.run(10.0, dbs_hz=1000.0)"),
    Probe("FrequencyEnvConfig(horizon=0)", "control", "horizon", code="FrequencyEnvConfig(horizon=0)"),
    Probe("FrequencyGymEnv.step(13)", "control", "action", code='gym("frequency", 13)'),
    Probe(
        "DaskExecutor(unreachable scheduler)",
        "control",
        "scheduler",
        raises=("ConnectionError",),
        code='parallel.DaskExecutor(scheduler="tcp://127.0.0.1:9", connect_timeout_s=1.0)',
    ),
    Probe("pdis(target_logp nan)", "control", "target_logp", code="imp.pdis(R, LP, np.full((2, 3), nan), 0.5)"),
    Probe("make_executor(workers=0)", "control", "workers", code='parallel.make_executor("processes", workers=0)'),
]


# ---------------------------------------------------------------------------------------------------- running
def _materialise(probe: Probe, tmp: Path) -> list[str]:
    for rel, content in probe.files.items():
        (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp / rel).write_text(content)
    return [a.replace("{tmp}", str(tmp)) for a in probe.argv]


def _env(probe: Probe, tmp: Path) -> dict[str, str]:
    return {
        **os.environ,
        "DBSOPE_DATA_DIR": str(tmp / "data"),
        "DBSOPE_FIGURES_DIR": str(tmp / "figs"),
        "DBSOPE_QUIET": "1",
        "TQDM_DISABLE": "1",
        "MPLBACKEND": "Agg",
        **probe.env,
    }


def run_cli(probe: Probe, tmp: Path, timeout_s: float = 90.0) -> tuple[str, str]:
    """(outcome, output) of a CLI probe: outcome is clear, unclear, traceback, hang or silent."""
    argv = _materialise(probe, tmp)
    try:
        res = subprocess.run(
            [sys.executable, "-m", *argv],
            capture_output=True,
            text=True,
            cwd=ROOT,
            env=_env(probe, tmp),
            timeout=timeout_s,
            preexec_fn=_limit_memory,
        )
    except subprocess.TimeoutExpired:
        return "hang", f"no answer within {timeout_s} s"
    out = res.stdout + res.stderr
    message = _without_usage(out)
    if res.returncode < 0 or "MemoryError" in res.stderr:
        return "hang", f"killed (return code {res.returncode})"
    if "Traceback" in res.stderr:
        return "traceback", out
    if res.returncode == 0:
        return "silent", out
    clear = res.returncode == probe.rc and probe.name in message and not (probe.absent and probe.absent in out)
    return ("clear" if clear else "unclear"), f"rc={res.returncode}\n{message}"


def _without_usage(out: str) -> str:
    """The output without argparse's usage block, which lists every option and so names any parameter."""
    lines, in_usage = [], False
    for line in out.splitlines():
        if line.startswith("usage:"):
            in_usage = True
            continue
        if in_usage and line.startswith(" "):
            continue
        in_usage = False
        lines.append(line)
    return "\n".join(lines)


API_DRIVER = """
import json, sys
code = sys.stdin.read()
try:
    exec(code, {})
except BaseException as e:
    print(json.dumps({"raised": [c.__name__ for c in type(e).__mro__], "message": str(e)}))
else:
    print(json.dumps({"raised": None}))
"""


def classify_api(raised: list[str] | None, message: str, probe: Probe) -> str:
    """silent (returned), hang (MemoryError), clear (an expected class naming the parameter), unclear (an expected
    class without the name, or ValueError/TypeError where another class was expected), traceback (anything else)."""
    if raised is None:
        return "silent"
    if "MemoryError" in raised:
        return "hang"
    if set(raised) & set(probe.raises):
        return "clear" if probe.name in message else "unclear"
    return "unclear" if set(raised) & {"ValueError", "TypeError"} else "traceback"


def run_api_isolated(probe: Probe, timeout_s: float = 60.0) -> tuple[str, str]:
    """(outcome, message) of an API probe run in its own interpreter (time and memory limited)."""
    try:
        res = subprocess.run(
            [sys.executable, "-c", API_DRIVER],
            input=PRELUDE + "\n" + probe.code,
            capture_output=True,
            text=True,
            cwd=ROOT,
            env=_env(probe, Path(tempfile.mkdtemp())),
            timeout=timeout_s,
            preexec_fn=_limit_memory,
        )
    except subprocess.TimeoutExpired:
        return "hang", f"no answer within {timeout_s} s"
    lines = [ln for ln in res.stdout.splitlines() if ln.startswith("{")]
    if res.returncode != 0 or not lines:
        return "hang", f"killed (return code {res.returncode}): {res.stderr[-300:]}"
    got = json.loads(lines[-1])
    outcome = classify_api(got["raised"], got.get("message", ""), probe)
    return outcome, f"{(got['raised'] or ['returned'])[0]}: {got.get('message', '')}"


def _limit_memory() -> None:
    """At most 4 GiB of address space per probe, so a probe that grows without bound fails instead of swapping."""
    import resource

    resource.setrlimit(resource.RLIMIT_AS, (4 * 2**30, 4 * 2**30))


# ---------------------------------------------------------------------------------------------------- tests
@pytest.mark.parametrize("probe", CLI, ids=[p.id for p in CLI])
def test_cli_bad_input_is_a_clear_error(probe: Probe, tmp_path: Path) -> None:
    outcome, out = run_cli(probe, tmp_path)
    assert outcome == "clear", f"{probe.id}: {outcome}\n{out}"


@pytest.mark.parametrize("probe", API, ids=[p.id for p in API])
def test_api_bad_input_is_a_clear_error(probe: Probe) -> None:
    namespace: dict[str, object] = {}
    exec(PRELUDE, namespace)
    with pytest.raises(Exception) as info:
        exec(probe.code, namespace)
    outcome = classify_api([c.__name__ for c in info.type.__mro__], str(info.value), probe)
    assert outcome == "clear", f"{probe.id}: {outcome}: {info.type.__name__}: {info.value}"


def test_every_category_of_the_issue_is_in_the_table() -> None:
    counts = Counter(p.category for p in (*CLI, *API))
    assert set(counts) == {"hang", "silent", "traceback", "integrity", "control"}
    assert len({p.id for p in (*CLI, *API)}) == len(CLI) + len(API)


def test_valid_inputs_next_to_the_refused_ones_still_work() -> None:
    """The defaults the validation must keep: ξ_β NaN means "calibrate", 0 Hz is an allowed frequency, γ = 1 and
    log-densities of score actions above 0 are fine."""
    import numpy as np

    from dbsope.envs.core import FrequencyEnvConfig, PatternEnvConfig
    from dbsope.envs.rewards import RewardConfig
    from dbsope.ope import importance as imp

    assert np.isnan(RewardConfig().xi_beta_mv2)
    assert FrequencyEnvConfig(freqs_hz=(0.0, 130.0), gamma=1.0).freqs_hz == (0.0, 130.0)
    assert PatternEnvConfig(gamma=0.0).gamma == 0.0
    r, lp = np.ones((2, 3)), np.full((2, 3), 3.0)
    assert imp.pdis(r, lp, lp, 0.5, log_density=True) == pytest.approx(1 + 0.5 + 0.25)


def main() -> int:
    """Run the table in subprocesses and print the counts per outcome, overall and per category."""
    rows = []
    for probe in (*CLI, *API):
        with tempfile.TemporaryDirectory() as tmp:
            outcome, detail = run_cli(probe, Path(tmp)) if probe.argv else run_api_isolated(probe)
        rows.append((probe, outcome))
        print(
            f"{outcome:9s} {'cli' if probe.argv else 'api'} {probe.category:9s} {probe.id}: "
            f"{' '.join(detail.split())[:160]}",
            flush=True,
        )
    total = Counter(o for _, o in rows)
    print(
        f"\n{len(rows)} inputs: "
        + ", ".join(f"{total[o]} {o}" for o in ("clear", "unclear", "traceback", "hang", "silent"))
    )
    for cat in ("hang", "silent", "traceback", "integrity", "control"):
        c = Counter(o for p, o in rows if p.category == cat)
        print(f"  {cat:9s} {sum(c.values()):3d}: " + ", ".join(f"{c[o]} {o}" for o in sorted(c)))
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--root":  # run the probes against another checkout
        ROOT = Path(sys.argv[2]).resolve()
    raise SystemExit(main())
