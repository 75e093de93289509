"""``dbsope evaluate`` / ``dbsope.evaluate`` (issue 22): a user's own policy through the command on smoke data,
bad input, the stored Exp. 5.1 numbers reproduced on the paper data, and bootstrap coverage on tabular MDPs."""

from __future__ import annotations

import json
import math
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from dbsope.cli import main
from dbsope.evaluation import intervals
from dbsope.evaluation.cli import JSON_KEYS
from dbsope.evaluation.core import COLUMNS, TRUTH_COLUMNS

REPO_DATA = Path(__file__).resolve().parents[1] / "data"

USER_MODULE = '''
import numpy as np

FREQS_HZ = np.array([0, 15, 30, 45, 60, 75, 90, 105, 120, 135, 150, 165, 180], dtype=float)


class BetaTracking:
    """Stimulate harder the higher the recent beta power: softmax over the 13 frequencies."""

    kind = "discrete"
    n_actions = 13

    def __init__(self, allowed=None):
        self.allowed = np.ones(13, bool) if allowed is None else np.isin(np.arange(13), allowed)

    def probs(self, states):
        beta = np.asarray(states)[:, 1].mean(axis=1)
        centre = np.clip(30.0 * beta, 0.0, 180.0)
        logits = -np.abs(FREQS_HZ[None, :] - centre[:, None]) / 40.0
        logits = np.where(self.allowed[None, :], logits, -np.inf)
        p = np.exp(logits - logits.max(axis=1, keepdims=True))
        return p / p.sum(axis=1, keepdims=True)

    def act(self, states, rng):
        p = self.probs(states)
        a = (p.cumsum(axis=1) < rng.random((len(p), 1))).sum(axis=1).clip(0, 12).astype(np.int64)
        return a, np.log(p[np.arange(len(p)), a])

    def log_prob(self, states, actions):
        p = self.probs(states)[np.arange(len(states)), np.asarray(actions, dtype=np.int64)]
        with np.errstate(divide="ignore"):
            return np.log(p)


class WrongShape(BetaTracking):
    def act(self, states, rng):
        return np.zeros((len(states), 2), dtype=np.int64), np.zeros(len(states))


def make_policy():
    return BetaTracking()


from dbsope.ope.adapters import LoggedData
from dbsope.ope.base import EstimateResult, TargetEstimate


class BehaviourMean(LoggedData):
    """A family registered after the fact: the behaviour's mean return, whatever the target."""

    methods = ("behaviour_mean",)

    def estimate(self, policies):
        v = float(self.trajectories.episode_returns().mean())
        return EstimateResult({"behaviour_mean": tuple(TargetEstimate(v) for _ in policies)})


def behaviour_mean(params, context):
    return BehaviourMean(params, context)


def low_frequencies():
    return BetaTracking(allowed=range(6))


def wrong_shape():
    return WrongShape()
'''


def _smoke_data(problem: str, path: Path, data_dir: Path, behaviour: str) -> Path:
    """Smoke-profile behaviour data (synthetic simulator, 2 behaviour ids x 4 episodes) logged by ``behaviour`` of
    ``userpolicy`` (frequency) or the periodic pattern with sigma 0.3 (pattern)."""
    import importlib

    from dbsope.agents.open_loop import FixedPattern, evenly_spaced_pattern
    from dbsope.data import Trajectories
    from dbsope.envs.core import make_env
    from dbsope.envs.rollout import rollout
    from dbsope.evaluation.sources import make_setup

    setup = make_setup(problem, "smoke", data_dir)
    if problem == "pattern":
        pol = FixedPattern(evenly_spaced_pattern(setup.env.n_pulses, setup.env.n_slots), sigma=0.3)
    else:
        pol = getattr(importlib.import_module("userpolicy"), behaviour)()
    parts = [rollout(make_env(setup.env), pol, 4, seed=11, policy_id=i, first_episode=4 * i) for i in range(2)]
    return Trajectories.concatenate(parts).save(path)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Path]]:
    """A user module ``userpolicy`` on sys.path, a data dir (the smoke calibration is computed once) and smoke-profile
    logs: frequency by ``low_frequencies`` (0-75 Hz only), pattern by the periodic pattern with σ = 0.3."""
    root = tmp_path_factory.mktemp("evaluate")
    (root / "userpolicy.py").write_text(textwrap.dedent(USER_MODULE))
    sys.path.insert(0, str(root))
    sys.modules.pop("userpolicy", None)
    try:
        data_dir = root / "data"
        yield {
            "root": root,
            "data_dir": data_dir,
            "frequency": _smoke_data("frequency", root / "freq.npz", data_dir, "low_frequencies"),
            "pattern": _smoke_data("pattern", root / "pattern.npz", data_dir, ""),
        }
    finally:
        sys.path.remove(str(root))
        sys.modules.pop("userpolicy", None)


def test_every_estimator_through_the_command_on_smoke_data(
    smoke: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from dbsope.ope import registry

    data_dir, out = smoke["data_dir"], tmp_path / "out.json"
    rc = main(
        [
            "evaluate",
            "--problem",
            "frequency",
            "--policy",
            "userpolicy:make_policy",
            "--data",
            str(smoke["frequency"]),
            "--profile",
            "smoke",
            "--estimators",
            "all",
            "--ground-truth",
            "3",
            "--n-bootstrap",
            "50",
            "--json",
            str(out),
            "--data-dir",
            str(data_dir),
        ]
    )
    printed = capsys.readouterr().out
    assert rc == 0
    doc = json.loads(out.read_text())
    assert set(doc) == set(JSON_KEYS)
    assert [r["method"] for r in doc["estimates"]] == [m for f in registry.FAMILIES for m in f.method_names]
    for row in doc["estimates"]:
        assert set(row) == set(COLUMNS) | set(TRUTH_COLUMNS)
        assert math.isfinite(row["estimate"]) and row["fit_s"] >= 0
        assert row["error"] == pytest.approx(row["estimate"] - doc["ground_truth"]["mean"])
        if row["family"] in intervals.WEIGHT_FAMILIES:
            assert row["ci_method"].startswith("bootstrap") and row["ci_low"] <= row["ci_high"]
            assert row["ess"] > 0 and 0 < row["top1pct_weight_share"] <= 1
        else:
            assert row["ci_method"].startswith("none (too costly") and row["ci_low"] is None
    assert doc["estimates"][0]["heldout_fit"] is not None  # the DL-MDP's held-out ELBO (first family)
    # the behaviour never took 90-180 Hz, the user's policy does: the support check says so, on the IS rows
    assert doc["support"]["unlogged_actions_hz"] and "never took" in doc["support"]["warning"]
    assert all(r["support_warning"] for r in doc["estimates"] if r["family"] in intervals.WEIGHT_FAMILIES)
    assert "SUPPORT WARNING" in printed and "pdwis" in printed
    assert len(doc["ground_truth"]["returns"]) == 3 and doc["ground_truth"]["simulator"] == "synthetic"


def test_bad_input_is_one_clear_line_and_exit_2(
    smoke: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from dbsope.data import Trajectories

    data_dir, freq, pattern, user_module = smoke["data_dir"], smoke["frequency"], smoke["pattern"], "userpolicy"
    nolog = Trajectories.load(freq)
    blp = nolog.behavior_logp.copy()
    blp[0, 0] = np.nan
    import dataclasses

    nolog_path = dataclasses.replace(nolog, behavior_logp=blp).save(tmp_path / "nolog.npz")
    base = ["evaluate", "--profile", "smoke", "--data-dir", str(data_dir), "--estimators", "is"]
    cases = [
        (["--problem", "frequency", "--policy", "nosuchpkg.mod:make", "--data", str(freq)], "nosuchpkg.mod"),
        (["--problem", "frequency", "--policy", f"{user_module}:nothing", "--data", str(freq)], "no attribute"),
        (["--problem", "frequency", "--policy", f"{user_module}:wrong_shape", "--data", str(freq)], "shape (B="),
        (["--problem", "frequency", "--policy", "periodic:130", "--data", str(freq)], "allowed frequencies"),
        (["--problem", "frequency", "--policy", "periodic:135", "--data", str(pattern)], "pattern problem"),
        (["--problem", "pattern", "--policy", "periodic", "--data", str(freq)], "frequency problem"),
        (
            ["--problem", "frequency", "--policy", "periodic:135", "--data", str(freq), "--estimators", "pdwis,nope"],
            "allowed: all, dlmdp",
        ),
        (["--problem", "frequency", "--policy", "periodic:135", "--data", str(nolog_path)], "behavior_logp"),
        (["--problem", "frequency", "--policy", "periodic:135", "--data", "paper:7"], "--profile paper"),
    ]
    for args, needle in cases:
        assert main(base + args) == 2, args
        err = capsys.readouterr().err
        assert err.startswith("dbsope evaluate: --") and needle in err and "Traceback" not in err, (args, err)
    # pattern: the score noise gives full support, and the command says so
    assert (
        main(
            [
                "evaluate",
                "--problem",
                "pattern",
                "--policy",
                "periodic",
                "--data",
                str(pattern),
                "--profile",
                "smoke",
                "--data-dir",
                str(data_dir),
                "--estimators",
                "is",
                "--n-bootstrap",
                "0",
            ]
        )
        == 0
    )
    assert "full support" in capsys.readouterr().out


def test_refit_intervals_and_same_seed_same_numbers(smoke: dict[str, Path]) -> None:
    """--refit-ci refits the learned families per resample; a seed fixes every number, and a family's interval
    does not depend on which other families run."""
    import dbsope

    kw = dict(
        problem="frequency",
        data=str(smoke["frequency"]),
        profile="smoke",
        data_dir=smoke["data_dir"],
        n_bootstrap=30,
        seed=4,
    )
    a = dbsope.evaluate("userpolicy:make_policy", estimators="is,fqe", refit_bootstrap=3, **kw)
    fqe = a.set_index("method").loc["fqe"]
    assert fqe["ci_method"] == "refit bootstrap over episodes, B=3" and fqe["ci_low"] <= fqe["ci_high"]
    b = dbsope.evaluate("userpolicy:make_policy", estimators="pdis,pdwis,tis,wis", **kw)
    cols = ["estimate", "ci_low", "ci_high", "ess", "top1pct_weight_share"]
    assert a[a.family == "is"][cols].reset_index(drop=True).equals(b[cols])
    c = dbsope.evaluate("userpolicy:make_policy", estimators="is", **{**kw, "seed": 5})
    assert not c[["ci_low", "ci_high"]].equals(b[["ci_low", "ci_high"]])


def test_a_newly_registered_family_is_picked_up(smoke: dict[str, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    import dbsope
    from dbsope.ope import registry

    extra = registry.Family(
        "mean", (registry.Method("behaviour_mean", "behaviour mean", "reference", 99),), (), "userpolicy:behaviour_mean"
    )
    monkeypatch.setattr(registry, "FAMILIES", (*registry.FAMILIES, extra))
    df = dbsope.evaluate(
        "userpolicy:make_policy",
        "frequency",
        str(smoke["frequency"]),
        estimators="pdwis,mean",
        refit_bootstrap=4,
        profile="smoke",
        data_dir=smoke["data_dir"],
        n_bootstrap=20,
    )
    row = df.set_index("method").loc["behaviour_mean"]
    from dbsope.data import Trajectories

    assert row["estimate"] == pytest.approx(Trajectories.load(smoke["frequency"]).episode_returns().mean())
    assert row["ci_method"] == "refit bootstrap over episodes, B=4" and row["ci_low"] <= row["ci_high"]
    assert "behaviour_mean" in dbsope.evaluation.select_estimators("all")[-1].methods


def test_import_dbsope_stays_light() -> None:
    import subprocess

    code = (
        "import sys, dbsope; dbsope.evaluate; import dbsope.evaluation.cli; "
        "assert 'torch' not in sys.modules and 'pandas' not in sys.modules, sorted(sys.modules)"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def _stored_target(problem: str, index: int, k: int, families: tuple[str, ...]) -> tuple[object, dict, int]:
    """Target ``index`` of the stored paper Exp. 5.1, its stored estimates (method → value) at k episodes per
    behaviour, repetition 0, and Exp. 5.1's estimator seed of that repetition."""
    from dbsope import cache
    from dbsope.experiments import ope_benchmark as ob
    from dbsope.experiments import ope_estimates as oe
    from dbsope.experiments import ope_targets as tg

    root, store = str(REPO_DATA), cache.Cache(REPO_DATA)
    cfg = ob.benchmark_config(problem, "paper")
    targets, behaviours = ob.policy_specs(cfg, root)
    data_tasks = ob.behaviour_data_tasks(cfg, behaviours, root)
    version = tg.simulation_code_version(data_tasks[0].env)
    keys = [store.key(tg.BEHAVIOUR_DATA_KIND, t, version) for t in data_tasks]
    tasks = ob.estimate_tasks(cfg, targets, [keys[r * 4 : (r + 1) * 4] for r in range(cfg.n_repetitions)], root)
    stored: dict[str, float] = {}
    for t in tasks:
        if t.family in families and t.repetition == 0 and t.episodes_per_behaviour == k:
            doc = store.load_key(
                oe.ESTIMATES_KIND, store.key(oe.ESTIMATES_KIND, t, oe.estimator_code_version(t.family))
            ).json(oe.ESTIMATES_FILE)
            assert doc["targets"][index] == targets[index].name
            stored.update({m: v[index] for m, v in doc["values"].items()})
    return targets[index], stored, ob.estimator_seed(cfg, 0)


@pytest.mark.skipif(not (REPO_DATA / "ope_estimates").is_dir(), reason="the paper artifacts are not in data/")
@pytest.mark.parametrize(
    "problem,families", [("frequency", ("is", "tpdis", "fqe")), ("pattern", ("is", "tpdis", "fqe"))]
)
def test_command_reproduces_the_stored_experiment_5_1_estimates(
    problem: str, families: tuple[str, ...], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Target 5 (π_1 mixed with μ_1 at c = 0.4, eq. 26) on paper:2400, repetition 0: every estimate equals the
    stored one bit for bit. DEIS/FQE fit target k of Exp. 5.1 with seed + k, so the command gets --seed seed + 5
    (the IS family does not depend on the seed)."""

    spec, stored, seed = _stored_target(problem, 5, 3, families)
    (tmp_path / f"stored_{problem}.py").write_text(
        textwrap.dedent(f"""
        from dbsope.experiments import ope_benchmark as ob
        from dbsope.experiments import ope_targets as tg

        def make():
            targets, _ = ob.policy_specs(ob.benchmark_config({problem!r}, "paper"), {str(REPO_DATA)!r})
            assert targets[5].name == {spec.name!r}
            return tg.build_policy(targets[5], {str(REPO_DATA)!r})
        """)
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    out = tmp_path / "out.json"
    assert (
        main(
            [
                "evaluate",
                "--problem",
                problem,
                "--policy",
                f"stored_{problem}:make",
                "--data",
                "paper:2400",
                "--estimators",
                ",".join(stored),
                "--n-bootstrap",
                "0",
                "--seed",
                str(seed + 5),
                "--data-dir",
                str(REPO_DATA),
                "--json",
                str(out),
            ]
        )
        == 0
    )
    got = {r["method"]: r["estimate"] for r in json.loads(out.read_text())["estimates"]}
    assert got == stored
    assert any(v != 0 for v in got.values())


@pytest.mark.skipif(not (REPO_DATA / "ope_estimates").is_dir(), reason="the paper artifacts are not in data/")
def test_checkpoint_policy_is_the_stored_target(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``--policy checkpoint:data/rl_checkpoint/<key>`` (target form) is Exp. 5.1's pattern target 0, π_1: the IS
    family's estimates equal the stored ones; a path that is no artifact is a clear error."""
    spec, stored, _ = _stored_target("pattern", 0, 3, ("is",))
    out = tmp_path / "out.json"
    args = [
        "evaluate",
        "--problem",
        "pattern",
        "--data",
        "paper:2400",
        "--estimators",
        "is",
        "--n-bootstrap",
        "0",
        "--data-dir",
        str(REPO_DATA),
    ]
    assert main(args + ["--policy", f"checkpoint:{REPO_DATA}/rl_checkpoint/{spec.target_key}", "--json", str(out)]) == 0
    got = {r["method"]: r["estimate"] for r in json.loads(out.read_text())["estimates"]}
    assert got == stored and any(v != 0 for v in got.values())
    capsys.readouterr()
    assert main(args + ["--policy", f"checkpoint:{tmp_path}"]) == 2
    assert "--policy checkpoint:" in capsys.readouterr().err


def test_bootstrap_coverage_on_tabular_mdps() -> None:
    """Nominal 0.95 percentile intervals of the IS family (PDIS, PDWIS, TIS, WIS) cover the exact value V_π of a
    random tabular MDP (4 states, 3 actions, horizon 4, γ = 0.5; μ a softmax policy at temperature 3, π = eq. 26's
    mixture at c = 0.5 of another, per-step ratios <= 1.55) in 200 repetitions of 100 logged episodes (seed
    2022 + rep), B = 200 resamples each, through the ``intervals.weight_bootstrap`` the command runs. Tolerance:
    the binomial 3σ band around 0.95 at n = 200, coverage in [0.904, 0.996]. (With heavy-tailed weights the
    percentile bootstrap undercovers: docs/evaluate.md.)"""
    from dbsope.ope import registry, tabular
    from dbsope.ope.base import EstimatorContext
    from dbsope.ope.importance import target_logp

    mdp = tabular.random_mdp(4, 3, gamma=0.5, horizon=4, seed=5)
    mu = tabular.random_policy(4, 3, seed=6, temperature=3.0)
    pi = tabular.mixture_policy(tabular.random_policy(4, 3, seed=7), mu, 0.5)
    truth = tabular.exact_value(mdp, pi)
    est = registry.family("is").make({}, EstimatorContext(horizon=4, seed=0))

    def run(d: object, p: object) -> dict[str, float]:
        return {m: v[0].value for m, v in est.fit(d).estimate([p]).estimates.items()}

    covered: dict[str, int] = {}
    for rep in range(200):
        traj = tabular.sample_trajectories(mdp, [mu], 100, seed=2022 + rep)
        idx = intervals.resample_indices(traj.n_episodes, 200, np.random.default_rng(rep))
        for m, vals in intervals.weight_bootstrap(run, traj, target_logp(traj, pi), idx).items():
            lo, hi = intervals.percentile_interval(vals, 0.95)
            covered[m] = covered.get(m, 0) + int(lo <= truth <= hi)
    coverage = {m: c / 200 for m, c in covered.items()}
    print("coverage at nominal 0.95 over 200 repetitions:", coverage)
    assert set(coverage) == {"pdis", "pdwis", "tis", "wis"}
    for m, c in coverage.items():
        assert 0.904 <= c <= 0.996, (m, c, coverage)
