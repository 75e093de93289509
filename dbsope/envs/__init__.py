"""The two DBS control MDPs (paper §3): batched environments, rewards, rollouts, ξ_β calibration, gymnasium ids.

    from dbsope.envs import FrequencyEnv, FrequencyEnvConfig, resolved_reward, rollout
    cfg = FrequencyEnvConfig()
    env = FrequencyEnv(cfg, resolved_reward(cfg, data_dir))   # ξ_β from the calibration artifact in data_dir
    data = rollout(env, policy, n_episodes=15, seed=0)

Importing this package registers ``dbsope/Pattern-v0`` and ``dbsope/Frequency-v0`` with gymnasium.
"""

from dbsope.envs.calibration import resolved_reward
from dbsope.envs.core import (
    FREQUENCIES_HZ,
    DBSEnv,
    EnvConfig,
    FrequencyEnv,
    FrequencyEnvConfig,
    PatternEnv,
    PatternEnvConfig,
    StepResult,
    frequency_action,
    make_env,
)
from dbsope.envs.gym_envs import FrequencyGymEnv, PatternGymEnv, register
from dbsope.envs.rewards import RewardConfig, frequency_reward, qoc_reward, window_means
from dbsope.envs.rollout import rollout
from dbsope.envs.seeding import episode_policy_rng, episode_seeds
from dbsope.envs.state import StateTracker

register()

__all__ = [
    "FREQUENCIES_HZ",
    "DBSEnv",
    "EnvConfig",
    "FrequencyEnv",
    "FrequencyEnvConfig",
    "PatternEnv",
    "PatternEnvConfig",
    "StepResult",
    "frequency_action",
    "make_env",
    "resolved_reward",
    "FrequencyGymEnv",
    "PatternGymEnv",
    "register",
    "RewardConfig",
    "frequency_reward",
    "qoc_reward",
    "window_means",
    "rollout",
    "episode_policy_rng",
    "episode_seeds",
    "StateTracker",
]
