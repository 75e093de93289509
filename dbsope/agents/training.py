"""Training loops for the RL controllers over the batched environment (paper §3.1-3.2, §5.1; mdp.md §5-6, §8).

Several controllers (named configs of ``actor_critic.CONFIGS`` or ``dqn.CONFIGS``, any seeds) train together on
one ``dbsope.envs`` batch: controller c acts on its own ``brains_per_controller`` rows of the batch, so the
simulator advances all their brains in one call per window. After every episode each controller is stored as a
``dbsope.cache`` artifact of kind ``rl_checkpoint``::

    policy.pt       agent.weights(): the actor (pattern) or Q-network (frequency) (torch.load weights_only)
    episode.npz     this episode's transitions (raw states, policy actions, rewards, next states, log-propensities,
                    executed pulses / frequencies, brain seeds): the replay buffer is rebuilt from these on resume
    curve.npz       the learning curve of episodes 1..k (one row per episode, ``CURVE_FIELDS``)
    summary.json    problem, config, episode, state scale, thresholds, the last curve row

The key holds the problem, the config name and values, the environment config in force (horizon, simulator,
thresholds), ``brains_per_controller``, the seed and the episode number, not the number of episodes planned, so
the 10-episode checkpoint of a 50-episode run is the behaviour policy μ_i of §5.1 and a run can be extended.
The full learner state (critic, target networks, optimisers, torch generator: ~4× the policy's size) is needed
only to resume, so it is not kept per episode: one file per run, ``<data_dir>/rl_learner/<run key>.pt`` plus a
sha256 sidecar naming the checkpoint it belongs to, overwritten after every episode (keep ``data/rl_learner/``
out of version control). An interrupted run resumes from the last episode whose checkpoint and learner state
match and gives the same result as an uninterrupted one (exploration streams are per (seed, controller,
episode), brains per (seed, episode)); without a matching learner state (e.g. data/ copied without it) training
restarts from episode 0 and, being deterministic, rewrites the same checkpoints.

The code lives in one module per job: ``training_setup`` (sizes, configs, seeding, cache keys), ``train_loop``
(the loop and resuming), ``checkpoints`` (storing, loading, pruning), ``controller_eval`` (controllers as
policies, their evaluation) and ``training_cli`` (this module's command line); this module is their public API.

One call trains a whole profile, e.g. the paper's 4 configs × 50 episodes × 200 steps of one problem::

    runs = train_controllers("frequency", profile="paper", seed=0)
    policy = controller_policy("frequency", "dqn_aq1e-4", episode=10, profile="paper", form="behaviour")
"""

from __future__ import annotations

from dbsope.agents.checkpoints import (
    controllers_stored,
    learner_path,
    load_checkpoint,
    load_weights,
    prune_checkpoints,
    read_learner,
    save_checkpoint,
    write_learner,
)
from dbsope.agents.controller_eval import (
    EVALUATION_PROFILES,
    EvaluationConfig,
    baseline_policies,
    best_controller,
    controller_policy,
    evaluate_controllers,
    evaluate_policy,
    evaluation_config,
    learning_curve,
    pulses_per_window,
    resolve_controller,
)
from dbsope.agents.train_loop import TrainingRun, curve_row, episode_arrays, train_controllers
from dbsope.agents.training_cli import main, train_command
from dbsope.agents.training_setup import (
    ARTIFACT_KIND,
    CURVE_FIELDS,
    PROBLEMS,
    PROFILES,
    Agent,
    AgentConfig,
    Problem,
    TrainingConfig,
    agent_config,
    agent_seed_sequence,
    check_gamma,
    checkpoint_config,
    config_names,
    controller_tag,
    env_config,
    exploration_rng,
    new_agent,
    state_scale_of,
    training_brain_seeds,
    training_config,
)

__all__ = [
    "ARTIFACT_KIND",
    "CURVE_FIELDS",
    "EVALUATION_PROFILES",
    "PROBLEMS",
    "PROFILES",
    "Agent",
    "AgentConfig",
    "EvaluationConfig",
    "Problem",
    "TrainingConfig",
    "TrainingRun",
    "agent_config",
    "agent_seed_sequence",
    "baseline_policies",
    "best_controller",
    "check_gamma",
    "checkpoint_config",
    "config_names",
    "controller_policy",
    "controller_tag",
    "controllers_stored",
    "curve_row",
    "env_config",
    "episode_arrays",
    "evaluate_controllers",
    "evaluate_policy",
    "evaluation_config",
    "exploration_rng",
    "learner_path",
    "learning_curve",
    "load_checkpoint",
    "load_weights",
    "main",
    "new_agent",
    "prune_checkpoints",
    "pulses_per_window",
    "read_learner",
    "resolve_controller",
    "save_checkpoint",
    "state_scale_of",
    "train_command",
    "train_controllers",
    "training_brain_seeds",
    "training_config",
    "write_learner",
]

if __name__ == "__main__":
    main()
