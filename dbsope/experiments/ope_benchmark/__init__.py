"""Experiment 5.1 of Gao et al. (ICCPS 2022), Figs. 9-10: offline evaluation of 20 target controllers per control
problem (mdp.md §6; ope.md). The pipeline behind ``notebooks/fig09_ope_pattern.ipynb`` and
``notebooks/fig10_ope_frequency.ipynb``, as functions over one ``OPEBenchmarkConfig``; every expensive stage is a
``dbsope.cache`` artifact, so a run resumes stage by stage and ``make figures`` (cached-only) never simulates:

1. controllers (``rl_checkpoint``, ``dbsope.agents.training``): 4 configs trained ``training.n_episodes`` episodes;
   targets π_i = the last checkpoint, behaviours μ_i = the ``behaviour_episode`` checkpoint, + 16 synthetic
   targets (eq. 26) → 20 targets (``ope_targets.policy_specs``);
2. behaviour data (``ope_behaviour_data``): ``n_repetitions`` × 4 behaviours × ``n_behaviour_episodes`` episodes of
   ``behaviour_horizon`` steps, exact log-propensities; one task per (repetition, behaviour);
3. ground truth (``ope_ground_truth``): each target (and each behaviour, for the paper's summary) for
   ``n_gt_episodes`` BGM episodes truncated at T_gt (mdp.md §6), one task per policy, common brains;
4. estimates (``ope_estimates``): every estimator family × repetition × data size k ∈ ``data_sizes`` (the first k
   episodes of each behaviour, |ρ^μ| = 4·k·T), one task each (``ope_estimates``);
5. metric tables (``ope_metrics``): RMSE, MAE, Spearman ρ, regret@1 over the 20 targets per repetition, mean ± std
   over repetitions, bootstrap CIs over targets; the ground-truth summary beside the paper's; the paper's claims.

Stages 2-4 are lists of independent tasks mapped with ``dbsope.parallel.map_cached`` on any executor (in-process,
local processes, Dask: the data directory must then be shared). One call runs a whole problem::

    from dbsope.experiments.ope_benchmark import benchmark_config, run_benchmark
    result = run_benchmark(benchmark_config("pattern", "paper"), executor=ex)     # hours at the paper profile
    result.tables["methods"]["dlmdp"]["rmse"]["mean"]                              # one value per data size

Modules: ``config`` (the config and its profiles), ``stages`` (the tasks of stages 2-4), ``run``
(``run_benchmark``), ``tables`` (stage 5) and ``cli``. Or from a shell: ``python -m dbsope.experiments.ope_benchmark
--problem both --profile paper --train-if-missing --backend dask --scheduler tcp://host:8786`` (``-p FIELD=JSON``
overrides a config field, e.g. ``-p behaviour_episode=5`` if the targets' true values do not spread widely enough;
the run prints that check).
"""

from dbsope.experiments.ope_benchmark.cli import main
from dbsope.experiments.ope_benchmark.config import (
    PROBLEM_SETTINGS,
    PROFILES,
    OPEBenchmarkConfig,
    benchmark_config,
    with_precision,
)
from dbsope.experiments.ope_benchmark.run import (
    METRICS_FILE,
    METRICS_KIND,
    BenchmarkResult,
    ensure_controllers,
    run_benchmark,
    stage_costs,
)
from dbsope.experiments.ope_benchmark.stages import (
    BOOT_STREAM,
    DATA_STREAM,
    EST_STREAM,
    GT_STREAM,
    behaviour_data_tasks,
    behaviour_env,
    estimate_tasks,
    estimator_seed,
    ground_truth_env,
    ground_truth_tasks,
    gt_steps,
    policy_specs,
    unresolved_env,
)
from dbsope.experiments.ope_benchmark.tables import (
    BOOTSTRAPPED,
    METRIC_NAMES,
    PAPER_GROUND_TRUTH,
    finite_lists,
    ground_truth_summary,
    metric_tables,
    paper_claims,
    ranking_reliability,
    value_summary,
    verdict,
)

__all__ = [
    "BOOTSTRAPPED",
    "BOOT_STREAM",
    "DATA_STREAM",
    "EST_STREAM",
    "GT_STREAM",
    "METRICS_FILE",
    "METRICS_KIND",
    "METRIC_NAMES",
    "PAPER_GROUND_TRUTH",
    "PROBLEM_SETTINGS",
    "PROFILES",
    "BenchmarkResult",
    "OPEBenchmarkConfig",
    "behaviour_data_tasks",
    "behaviour_env",
    "benchmark_config",
    "ensure_controllers",
    "estimate_tasks",
    "estimator_seed",
    "finite_lists",
    "ground_truth_env",
    "ground_truth_summary",
    "ground_truth_tasks",
    "gt_steps",
    "main",
    "metric_tables",
    "paper_claims",
    "policy_specs",
    "ranking_reliability",
    "run_benchmark",
    "stage_costs",
    "unresolved_env",
    "value_summary",
    "verdict",
    "with_precision",
]
