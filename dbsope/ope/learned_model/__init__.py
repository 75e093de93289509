"""Learned simulators for OPE (Gao et al., ICCPS 2022, §4.1, eqs. 16–25; ope.md §2): everything the DL-MDP
(``dbsope.ope.dlmdp``), its feed-forward ablation (``dbsope.ope.feedforward``) and DL-MDP+
(``dbsope.ope.dlmdp_plus``) share. Those three are leaves: each imports from here and none from another.

- ``core``: the action encoding, the shared training fields and profiles, Gaussian MLP blocks, standardisers and
  the ``LearnedMDP`` base class with its registry of model kinds;
- ``training``: logged transitions (eq. 18), the seeded (optionally stratified) split, held-out k-step windows,
  the training loop with held-out selection (eq. 21);
- ``rollout``: the truncation horizon and model-based evaluation of target policies (eqs. 16–17);
- ``checkpoints``: save and load a fitted model.
"""

from dbsope.ope.learned_model.checkpoints import CHECKPOINT_FORMAT, build_model, load_checkpoint, save_checkpoint
from dbsope.ope.learned_model.core import (
    MODEL_KINDS,
    TRAINING_PROFILES,
    ActionEncoding,
    GaussianMLP,
    LearnedMDP,
    Standardizer,
    check_training_fields,
    config_from_dict,
    config_to_dict,
    gaussian_nll,
    kl_to_standard_normal,
    layer_sizes,
    seeded_linear,
)
from dbsope.ope.learned_model.rollout import (
    RolloutConfig,
    Rollouts,
    ValueEstimate,
    evaluate_policies,
    rollout,
    truncation_horizon,
)
from dbsope.ope.learned_model.training import (
    FitResult,
    KStepData,
    TrainingHistory,
    progress_bar,
    seeded_streams,
    split_episodes,
    stratified_split,
    torch_generator,
    train_model,
    transitions,
)

__all__ = [
    "CHECKPOINT_FORMAT",
    "MODEL_KINDS",
    "TRAINING_PROFILES",
    "ActionEncoding",
    "FitResult",
    "KStepData",
    "GaussianMLP",
    "LearnedMDP",
    "RolloutConfig",
    "Rollouts",
    "Standardizer",
    "TrainingHistory",
    "ValueEstimate",
    "build_model",
    "check_training_fields",
    "config_from_dict",
    "config_to_dict",
    "evaluate_policies",
    "gaussian_nll",
    "kl_to_standard_normal",
    "layer_sizes",
    "load_checkpoint",
    "progress_bar",
    "rollout",
    "save_checkpoint",
    "seeded_linear",
    "seeded_streams",
    "split_episodes",
    "stratified_split",
    "torch_generator",
    "train_model",
    "transitions",
    "truncation_horizon",
]
