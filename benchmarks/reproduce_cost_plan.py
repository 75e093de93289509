"""The work of ``dbsope reproduce --profile PROFILE`` for the cost model (``benchmarks/reproduce_cost.py``, issue 21,
item 4): every task in submission order, derived from the stage configs (never hard-coded) — simulated brain-s per
batch size, agent gradient updates, DL-MDP steps, estimator fits — and the groups and data dependencies of the DAG."""

from __future__ import annotations

from dataclasses import dataclass

WINDOW_KEYS = (
    "training",
    "behaviour",
    "gt",
    "evaluation",
    "alg1_visit",
    "alg1_truth",
    "calibration",
    "openloop",
    "pattern_search",
)
"""Overhead kinds: which measured stage's overhead per brain-s applies to a task's simulation."""


@dataclass(frozen=True)
class Task:
    """One unit the executor runs: simulation per (kind, batch size), agent updates, DL-MDP steps, an estimator fit."""

    name: str
    stage: str
    group: str
    """Tasks of one ``executor.map`` call (a barrier in the code's schedule)."""
    sim: tuple[tuple[str, int, float], ...] = ()
    """(overhead kind, batch size, brain-s)."""
    updates: tuple[tuple[str, int], ...] = ()
    """(agent type "actor_critic"/"dqn", gradient updates)."""
    dlmdp_steps: int = 0
    fit: tuple[str, str, int] | None = None
    """(problem, family, episodes per behaviour) of an estimator fit."""
    needs: tuple[str, ...] = ()
    """Groups this task's inputs come from (its data dependencies)."""

    @property
    def brain_s(self) -> float:
        return sum(b for _, _, b in self.sim)


def batches(n_episodes: int, batch_size: int) -> list[int]:
    """The batch sizes ``dbsope.envs.rollout`` uses for ``n_episodes`` episodes."""
    return [min(batch_size, n_episodes - lo) for lo in range(0, n_episodes, batch_size)]


def rollout_sim(
    kind: str, n_episodes: int, batch_size: int, windows: int, window_s: float
) -> list[tuple[str, int, float]]:
    """Brain-s of a rollout per batch size (warm-up windows included in ``windows``)."""
    out: dict[int, float] = {}
    for b in batches(n_episodes, batch_size):
        out[b] = out.get(b, 0.0) + b * windows * window_s
    return [(kind, b, v) for b, v in sorted(out.items())]


def updates_after_start(n_steps: int, transitions_per_step: int, learning_starts: int, updates_per_step: int) -> int:
    """Gradient updates of an agent observing ``transitions_per_step`` per step for ``n_steps`` steps: ``update``
    is a no-op while its buffer holds fewer than ``learning_starts`` transitions (``dqn``/``actor_critic``)."""
    first = -(-learning_starts // transitions_per_step) - 1  # first 0-based step whose update runs
    return max(0, n_steps - first) * updates_per_step


def training_tasks(profile: str, split: bool = False) -> list[Task]:
    """``controllers``: one task per problem (its 4 controllers on one batch) with its held-out evaluation; with
    ``split``, the proposed layout: one task per controller (its own brains), then one evaluation task per problem
    (results bit-identical, docs/performance.md)."""
    from dbsope.agents import training as tr

    t = tr.training_config(profile)
    ev = tr.evaluation_config(profile)
    bgm = t.simulator == "bgm"
    out = []
    for problem in tr.PROBLEMS:
        window_s = tr.env_config(problem, t).window_ms / 1000.0
        names = tr.config_names(problem)
        agent = "actor_critic" if problem == "pattern" else "dqn"
        per: list[tuple[str, int, tuple[tuple[str, int, float], ...], int]] = []
        for n in names:
            a = tr.agent_config(problem, n)
            ups = updates_after_start(
                t.n_episodes * t.horizon, t.brains_per_controller, a.learning_starts, a.updates_per_step
            )
            bs = t.n_episodes * t.brains_per_controller * (t.horizon + t.warmup_windows) * window_s
            per.append((n, t.brains_per_controller, (("training", 0, bs),), ups))
        n_policies = len(names) + len(tr.baseline_policies())
        evaluation = rollout_sim("evaluation", ev.n_episodes, ev.batch_size, ev.n_steps + t.warmup_windows, window_s)
        evaluation = [(k, b, v * n_policies) for k, b, v in evaluation]
        if split:
            for n, b, sim, ups in per:
                sim = tuple((k, b, v) for k, _, v in sim)
                out.append(
                    Task(
                        f"train_{problem}/{n}",
                        "controllers",
                        "controllers/train",
                        sim if bgm else (),
                        ((agent, ups),),
                        needs=("calibration",),
                    )
                )
            continue
        B = len(names) * t.brains_per_controller
        sim = [("training", B, sum(v for _, _, sims, _ in per for _, _, v in sims)), *evaluation]
        out.append(
            Task(
                f"train_{problem}",
                "controllers",
                "controllers/train",
                tuple(sim) if bgm else (),
                ((agent, sum(u for *_, u in per)),),
                needs=("calibration",),
            )
        )
    if split:
        for problem in tr.PROBLEMS:
            window_s = tr.env_config(problem, t).window_ms / 1000.0
            n_policies = len(tr.config_names(problem)) + len(tr.baseline_policies())
            evaluation = rollout_sim(
                "evaluation", ev.n_episodes, ev.batch_size, ev.n_steps + t.warmup_windows, window_s
            )
            sim = tuple((k, b, v * n_policies) for k, b, v in evaluation)
            out.append(
                Task(
                    f"evaluate_{problem}",
                    "controllers",
                    "controllers/evaluation",
                    sim if bgm else (),
                    needs=("controllers/train",),
                )
            )
    return out


def benchmark_tasks(problem: str, profile: str, batch_size: int = 8) -> list[Task]:
    """Experiment 5.1 of one problem: behaviour data, ground truth, then every estimator family (one map each)."""
    from dbsope.agents import training as tr
    from dbsope.experiments import ope_benchmark as ob

    cfg = ob.benchmark_config(problem, profile)
    env = ob.unresolved_env(cfg)
    window_s = env.window_ms / 1000.0
    n_b = len(tr.config_names(problem))
    n_targets = n_b * (1 + len(cfg.mixture_weights))
    stage = f"ope_{problem}"
    bgm = cfg.training.simulator == "bgm"
    out = []
    for r in range(cfg.n_repetitions):
        for i in range(n_b):
            sim = rollout_sim(
                "behaviour", cfg.n_behaviour_episodes, batch_size, cfg.behaviour_horizon + env.warmup_windows, window_s
            )
            out.append(
                Task(
                    f"{stage}/data_r{r}_b{i}",
                    stage,
                    f"{stage}/data",
                    tuple(sim) if bgm else (),
                    needs=("controllers/train",),
                )
            )
    T_gt = ob.gt_steps(cfg)
    for k in range(n_targets + n_b):
        sim = rollout_sim("gt", cfg.n_gt_episodes, batch_size, T_gt + env.warmup_windows, window_s)
        out.append(
            Task(f"{stage}/gt_{k}", stage, f"{stage}/gt", tuple(sim) if bgm else (), needs=("controllers/train",))
        )
    for f in cfg.families:
        for r in range(cfg.n_repetitions):
            for kk in cfg.data_sizes:
                out.append(
                    Task(
                        f"{stage}/est_{f}_r{r}_k{kk}",
                        stage,
                        f"{stage}/est_{f}",
                        fit=(problem, f, kk),
                        needs=(f"{stage}/data",),
                    )
                )
    return out


def alg1_tasks(profile: str) -> list[Task]:
    """``ope_rl``: one task per (method, seed) — visits (1 brain), held-out truth, updates, DL-MDP refits."""
    from dbsope.experiments import ope_rl

    cfg = ope_rl.experiment_config(profile)
    agent = "actor_critic" if cfg.problem == "pattern" else "dqn"
    a = ope_rl.candidate_config(cfg, cfg.candidate_names[0])
    n_visits, n_c = len(cfg.visit_episodes), len(cfg.candidate_names)
    n_offline = cfg.n_episodes - n_visits
    per_offline = (
        cfg.horizon * a.updates_per_step if cfg.offline_updates_per_episode is None else cfg.offline_updates_per_episode
    )
    visit_updates = updates_after_start(n_visits * cfg.horizon, 1, a.learning_starts, a.updates_per_step)
    out = []
    for m in cfg.methods:
        for s in cfg.seeds:
            pc = ope_rl.planned_cost(cfg, m)
            sim = [("alg1_visit", 1, pc["bgm_brain_s_visits"])]
            if pc["bgm_brain_s_truth"]:
                sim.append(("alg1_truth", cfg.truth_episodes, pc["bgm_brain_s_truth"]))
            out.append(
                Task(
                    f"ope_rl/{m}_s{s}",
                    "ope_rl",
                    "ope_rl",
                    tuple(sim) if cfg.simulator == "bgm" else (),
                    ((agent, visit_updates + n_offline * n_c * per_offline),),
                    int(pc["dlmdp_fit_steps"]),
                    needs=("calibration",),
                )
            )
    return out


def notebook_tasks(profile: str) -> list[Task]:
    """What the notebooks simulate themselves (main process, one after the other, after every stage): Figs. 5-6's
    open-loop runs and the Fig. 5 pattern search plan (its CEM populations and held-out validations)."""
    from dbsope.config import resolve
    from dbsope.experiments import open_loop_runs as ol
    from dbsope.experiments import pattern_search_plan as psp

    fig = ol.OpenLoopFigConfig(**ol.FIG_PROFILES[profile])
    w = fig.window_ms / 1000.0
    openloop = (("openloop", fig.n_brains, len(ol.RUNS) * fig.n_brains * (fig.n_windows + 1) * w),)
    cfg = resolve(psp.PatternSearchConfig, psp.PROFILES, profile)
    w = cfg.window_ms / 1000.0
    n_train, n_held = len(cfg.train_seeds), len(cfg.heldout_seeds)
    per_pattern = n_train * cfg.n_windows * w
    per_validation = n_held * (cfg.n_windows + 1) * w  # + the warm-up window of each validation objective
    searches = [(g, cfg.n_pulses) for g in cfg.grids_ms] + [(cfg.grids_ms[0], k) for k in cfg.efficiency_pulses]
    n_patterns = 0
    for i, (g, k) in enumerate(searches):
        fine = 0 < i < len(cfg.grids_ms)
        if fine:
            n_patterns += cfg.fine_population * cfg.fine_n_iterations
        else:
            c = psp.cem_config(cfg, g, k)
            n_patterns += c.population * c.n_iterations
    n_searches = len(searches)
    if cfg.local_refinement:
        n_patterns += cfg.fine_population * cfg.fine_n_iterations
        n_searches += 1
    n_slots0 = int(round(cfg.window_ms / cfg.grids_ms[0]))
    n_validations = n_searches + 1 + len(cfg.efficiency_pulses) + 2 + len(psp.burst_family(n_slots0, cfg.n_pulses))
    warmups = n_searches * n_train * w  # one warm-up window per search objective
    search = (
        ("pattern_search", n_train, n_patterns * per_pattern + warmups),
        ("pattern_search_validation", n_held, n_validations * per_validation),
    )
    sim_ok = cfg.simulator == "bgm"
    return [
        Task("fig05_06/open_loop", "notebooks", "notebooks", openloop, needs=("calibration",)),
        Task("fig05/pattern_search", "notebooks", "notebooks", search if sim_ok else (), needs=("calibration",)),
    ]


def calibration_task() -> Task:
    """ξ_β (``dbsope.envs.calibration``), computed once by the first task that needs it."""
    from dbsope.envs.calibration import CalibrationConfig, brain_seconds

    cfg = CalibrationConfig()
    return Task("calibration", "calibration", "calibration", (("calibration", cfg.n_brains, brain_seconds(cfg)),))


def paper_plan(profile: str = "paper", split_training: bool = False) -> list[Task]:
    """Every task of ``dbsope reproduce --profile PROFILE`` in submission order (``split_training``: the proposed
    one task per controller)."""
    return [
        calibration_task(),
        *training_tasks(profile, split_training),
        *benchmark_tasks("pattern", profile),
        *benchmark_tasks("frequency", profile),
        *alg1_tasks(profile),
        *notebook_tasks(profile),
    ]
