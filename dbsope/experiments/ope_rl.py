"""Algorithm 1 of Gao et al. (ICCPS 2022): OPE-enriched offline RL when the patient is rarely available
(§4.2, §5.2, Appendix E, Fig. 11; protocol docs/mdp.md §7).

Four candidate controllers Π = {π^(1), …, π^(4)} (the DQN α_q of §5.1.2, or the actor-critic pairs of §5.1.1 for
the variant the paper mentions at the end of §4.2) train for ``n_episodes`` (max_epi = 50) episodes of ``horizon``
(max_iter = 200) steps. The patient (the BGM) is available at episodes ``epi mod f_patient == 0`` (f_patient = 5):

- **visit** (Alg. 1 lines 5-15): the deployed candidate π̃ acts on a new PD brain (its behaviour form: ε-greedy,
  ε = 0.1, or the Gaussian-smoothed actor), learns online with its own update rule after every step (eq. 15 for the
  DQN, eqs. 10-11 for the actor-critic: ``agent.update()``, minibatches from B -- the "batch updates" extension the
  paper allows) and every tuple (s, u, r, s') joins the buffer B. Every candidate's replay buffer *is* B: each
  observes every visit tuple, only π̃ updates during the visit.
- **between visits** (lines 17-19): every candidate makes ``offline_updates_per_episode`` (max_iter) updates on B.
- **OPE** (lines 21-29), ``ope_lead_episodes`` (1) episode before each visit: the DL-MDP (``dbsope.ope.dlmdp``,
  eq. 21) is refitted from scratch on B, each candidate's target form interacts with it (eqs. 16-17) from the
  visits' initial states, and the candidate with the largest estimated return (eq. 5: Σ γ^j r_j, γ = 0.5, the
  model rollout truncated at T_gt where γ^T·max|r|/(1 − γ) ≤ 1e-4, mdp.md §6) becomes π̃.
- **baseline** (method ``"random"``): the same loop, π̃ drawn uniformly from Π at each visit instead.

Both methods of a seed share everything that is not the selection rule (common random numbers): the candidates'
initial weights (``training.new_agent`` streams), the first deployed candidate, the visit brains and the
exploration streams, so their curves can be compared seed by seed.

Regret of a selection (Fig. 11 companion): at every OPE episode all candidates' target forms also run on
``truth_episodes`` held-out BGM brains (the same brains every time, seed ``truth_seed``) for ``truth_steps`` = T_gt
steps; regret = J(best) − J(chosen) in the discounted return the selection estimates, next to the expected regret
of a uniform pick among the same candidates.

Caching (``dbsope.cache``): each (method, seed) run is one artifact of kind ``ope_rl_run`` (``run.npz``: the visit
episodes and per-selection estimates / truths; ``summary.json``: the records and the cost). Within a run the state
after each visit block (agents with optimisers and generators, B, records) is written atomically to
``<data_dir>/.resume/ope_rl_run/<key>/state.pt`` (``torch.load(weights_only=True)``) and removed once the artifact
is sealed, so an interrupted run resumes at its last finished visit with an identical result. The (method, seed)
runs are independent tasks: ``run_experiment(cfg, executor=dbsope.parallel.make_executor("dask", ...))`` maps
them over any ``dbsope.parallel`` executor::

The code lives in one module per job: ``ope_rl_config`` (parameters, candidates, streams), ``ope_rl_algorithm``
(one run), ``ope_rl_state`` (the run state, result and resume file), ``ope_rl_cache`` (artifacts, tasks, cost) and
``ope_rl_stats`` (curves, claim, regret); this module is their public API::

    from dbsope.experiments import ope_rl
    cfg = ope_rl.experiment_config("paper")                 # 4 seeds × {ope, random}, 50 episodes × 200 steps
    runs = ope_rl.run_experiment(cfg)                      # {(method, seed): RunResult}, cached
    ope_rl.claim_check(runs, cfg.claim_from_episode)       # the paper's §5.2 claim, per visit and paired
"""

from __future__ import annotations

from dbsope.experiments.ope_rl_algorithm import buffer_trajectories, rank_correlation, run_algorithm1
from dbsope.experiments.ope_rl_cache import (
    ALGORITHM_VERSION,
    RunTask,
    code_version,
    load_run,
    planned_cost,
    run_experiment,
    run_key_config,
    run_task,
)
from dbsope.experiments.ope_rl_config import (
    ARTIFACT_KIND,
    METHODS,
    PROFILES,
    OpeRLConfig,
    action_encoding,
    candidate_config,
    dlmdp_config,
    experiment_config,
    first_deployed,
    new_candidates,
    random_choice,
    reward_in_force,
    run_env,
    run_reward,
    training_of,
    visit_brain_seed,
)
from dbsope.experiments.ope_rl_state import COST_FIELDS, RESUME_DIR, RunResult, RunState, load_resume, save_resume
from dbsope.experiments.ope_rl_stats import claim_check, cost_summary, curves, regret_summary

__all__ = [
    "ALGORITHM_VERSION",
    "ARTIFACT_KIND",
    "COST_FIELDS",
    "METHODS",
    "PROFILES",
    "RESUME_DIR",
    "OpeRLConfig",
    "RunResult",
    "RunState",
    "RunTask",
    "action_encoding",
    "buffer_trajectories",
    "candidate_config",
    "claim_check",
    "code_version",
    "cost_summary",
    "curves",
    "dlmdp_config",
    "experiment_config",
    "first_deployed",
    "load_resume",
    "load_run",
    "new_candidates",
    "planned_cost",
    "random_choice",
    "rank_correlation",
    "regret_summary",
    "reward_in_force",
    "run_algorithm1",
    "run_env",
    "run_experiment",
    "run_key_config",
    "run_reward",
    "run_task",
    "save_resume",
    "training_of",
    "visit_brain_seed",
]
