"""Batched DBS control environments: B brains step together, one step = one T_w window for every brain.

Paper §3.1 (pattern control, eqs. 1-4) and §3.2 (frequency control, eqs. 12-13); constants from mdp.md §1-4.
An episode (``reset(seeds)``) is a new random brain per seed, then ``warmup_windows`` windows without stimulation;
s_0 is the state of the last warm-up window. ``step(actions)`` stimulates every brain for one window and returns
(s_{j+1}, r_j, done, info); ``done`` turns true after ``horizon`` steps, and a further step is an error.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal, Protocol

import numpy as np

from dbsope.config import KEY_NEUTRAL
from dbsope.envs.rewards import RewardConfig, frequency_reward, qoc_reward, window_means
from dbsope.envs.state import RecordingLike, StateTracker, stack_onsets
from dbsope.policy import ActionKind, project_scores
from dbsope.versions import check_precision

"""The simulator precisions an environment config accepts (``EnvConfig.precision``)."""


@dataclass(frozen=True)
class EnvConfig:
    """What both control MDPs share (mdp.md §1-4)."""

    condition: Literal["healthy", "pd"] = "pd"
    """The brains of every episode (the MDPs are defined on PD brains; "healthy" serves as a reference)."""
    window_ms: float = 2000.0
    """T_w: one MDP step (mdp.md §1)."""
    state_period_ms: float = 100.0
    """m_s: spacing of the l = T_w / m_s state samples (mdp.md §2)."""
    warmup_windows: int = 1
    horizon: int = 200
    gamma: float = 0.5
    reward: RewardConfig = field(default_factory=RewardConfig)
    """ξ_β NaN means "the calibrated value": the pipeline edge resolves it once, with its data directory
    (``dbsope.envs.calibration.resolved_reward(config, data_dir)``), and hands the finite ``RewardConfig`` to the
    environment; an environment never calibrates by itself."""
    simulator: Literal["bgm", "synthetic"] = "bgm"
    """"bgm": ``dbsope.bgm.BrainBatch``; "synthetic": ``dbsope.envs.synthetic`` (fast stand-in for tests)."""
    impl: Literal["kernel", "reference"] = "kernel"
    n_threads: int | None = None
    precision: Literal["float64", "float32"] = field(default="float64", metadata=KEY_NEUTRAL)
    """The BGM kernel's arithmetic (``dbsope.bgm.BrainBatch(precision=...)``, docs/simulator.md §Speed): "float64"
    (default, the stored paper data) or the opt-in "float32" (≈ 2.9× faster, validated against the original's
    standard errors, not bit-compatible: its artifacts carry another simulator version). The synthetic stand-in
    computes in float64 either way; a float32 config of it still keys and versions its artifacts apart."""

    def __post_init__(self) -> None:
        if self.condition not in ("healthy", "pd"):
            raise ValueError(f"condition must be 'healthy' or 'pd', got {self.condition!r}")
        for name in ("horizon", "warmup_windows"):
            if not _is_int(getattr(self, name)):
                raise ValueError(f"{name} must be an integer >= 1, got {getattr(self, name)!r}")
        if self.horizon < 1 or self.warmup_windows < 1:
            raise ValueError(f"horizon and warmup_windows must be >= 1, got {self.horizon}, {self.warmup_windows}")
        _check_real("gamma", self.gamma, 0.0, 1.0)
        _check_real("window_ms", self.window_ms, 0.0, None, low_open=True)
        _check_real("state_period_ms", self.state_period_ms, 0.0, None, low_open=True)
        if self.n_threads is not None and (not _is_int(self.n_threads) or self.n_threads < 1):
            raise ValueError(f"n_threads must be None or an integer >= 1, got {self.n_threads!r}")
        if self.impl not in ("kernel", "reference"):
            raise ValueError(f"impl must be 'kernel' or 'reference', got {self.impl!r}")
        if not isinstance(self.reward, RewardConfig):
            raise TypeError(f"reward must be a RewardConfig, got {type(self.reward).__name__}")
        n = self.window_ms / self.state_period_ms
        if self.window_ms <= 0 or n != round(n):
            raise ValueError(
                f"window_ms ({self.window_ms}) must be a positive multiple of state_period_ms ({self.state_period_ms})"
            )
        if self.simulator not in ("bgm", "synthetic"):
            raise ValueError(f"simulator must be 'bgm' or 'synthetic', got {self.simulator!r}")
        check_precision(self.precision)
        if self.precision != "float64" and self.impl != "kernel":
            raise ValueError(
                f"precision={self.precision!r} needs impl='kernel' (the reference is float64 only), got {self.impl!r}"
            )

    @property
    def n_state_samples(self) -> int:
        return int(round(self.window_ms / self.state_period_ms))

    @property
    def state_shape(self) -> tuple[int, int]:
        return (2, self.n_state_samples)


@dataclass(frozen=True)
class PatternEnvConfig(EnvConfig):
    """Pattern control (paper eq. 2, mdp.md §3): one slot per ``slot_ms``, exactly ``n_pulses`` pulses a window."""

    slot_ms: float = 10.0
    n_pulses: int = 90
    """90 pulses per 2 s: the 45 Hz equivalent of the paper's pattern controller."""

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_real("slot_ms", self.slot_ms, 0.0, None, low_open=True)
        if not _is_int(self.n_pulses):
            raise ValueError(f"n_pulses must be an integer, got {self.n_pulses!r}")
        n = self.window_ms / self.slot_ms
        if n != round(n):
            raise ValueError(f"window_ms ({self.window_ms}) must be a multiple of slot_ms ({self.slot_ms})")
        if not 0 < self.n_pulses <= n:
            raise ValueError(f"n_pulses must be in [1, {int(n)}], got {self.n_pulses}")

    @property
    def n_slots(self) -> int:
        return int(round(self.window_ms / self.slot_ms))


MAX_FREQ_HZ = 1000.0
"""Frequencies the simulator accepts are below this (``dbsope.bgm.batch.MAX_DBS_HZ``)."""


def _is_int(value: object) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _is_real(value: object) -> bool:
    return (
        isinstance(value, (int, float, np.integer, np.floating))
        and not isinstance(value, (bool, np.bool_))
        and bool(np.isfinite(value))
    )


def _check_real(name: str, value: object, low: float, high: float | None, low_open: bool = False) -> None:
    """A ``ValueError`` naming ``name`` unless ``value`` is a finite number in [low, high] ((low, ...] if
    ``low_open``; no upper bound for ``high`` None)."""
    ok = _is_real(value) and (value > low if low_open else value >= low) and (high is None or value <= high)  # type: ignore[operator]
    if not ok:
        span = f"{'(' if low_open else '['}{low:g}, {'inf)' if high is None else f'{high:g}]'}"
        raise ValueError(f"{name} must be a finite number in {span}, got {value!r}")


FREQUENCIES_HZ: tuple[float, ...] = tuple(float(f) for f in range(0, 181, 15))
"""Eq. (12): the 13 allowed frequencies, 0, 15, ..., 180 Hz."""


@dataclass(frozen=True)
class FrequencyEnvConfig(EnvConfig):
    """Frequency control (paper eqs. 12-13, mdp.md §3-4)."""

    freqs_hz: tuple[float, ...] = FREQUENCIES_HZ
    cost_per_hz: float = 0.002
    """C of eq. (13), per Hz."""

    def __post_init__(self) -> None:
        super().__post_init__()
        ok = (
            isinstance(self.freqs_hz, (tuple, list))
            and len(self.freqs_hz) >= 1
            and all(_is_real(f) and 0 <= f < MAX_FREQ_HZ for f in self.freqs_hz)
        )
        if not ok:
            raise ValueError(
                f"freqs_hz must be a non-empty sequence of frequencies in [0, {MAX_FREQ_HZ:g}) Hz, "
                f"got {self.freqs_hz!r}"
            )
        _check_real("cost_per_hz", self.cost_per_hz, 0.0, None)


class Simulator(Protocol):
    """The part of ``dbsope.bgm.BrainBatch`` the environments use."""

    n_brains: int

    @property
    def t_ms(self) -> float: ...

    def run(self, duration_ms: float, **stimulus: Any) -> RecordingLike: ...


def make_simulator(config: EnvConfig, seeds: Sequence[int], condition: str | None = None) -> Simulator:
    """A batch of brains, one per seed, as ``config`` says (``condition`` overrides the config's)."""
    cond = config.condition if condition is None else condition
    if config.simulator == "synthetic":
        from dbsope.envs.synthetic import SyntheticBrainBatch

        return SyntheticBrainBatch(cond, [int(s) for s in seeds])
    from dbsope.bgm import BrainBatch

    seed_list = [int(s) for s in seeds]
    return BrainBatch(cond, seed_list, impl=config.impl, n_threads=config.n_threads, precision=config.precision)


def checked_reward(config: EnvConfig, reward: RewardConfig | None) -> RewardConfig:
    """The reward an environment runs with: ``reward`` (a config whose ξ_β is NaN takes its calibrated value from
    the caller), else the config's own, which must then be finite."""
    own = config.reward
    if reward is None:
        if not np.isfinite(own.xi_beta_mv2):
            raise ValueError(
                'config.reward.xi_beta_mv2 is NaN ("calibrate"): resolve it where the data directory '
                "is known and pass reward=dbsope.envs.calibration.resolved_reward(config, data_dir)"
            )
        return own
    if not np.isfinite(reward.xi_beta_mv2):
        raise ValueError(f"reward.xi_beta_mv2 must be finite, got {reward.xi_beta_mv2}")
    if replace(reward, xi_beta_mv2=1.0) != replace(own, xi_beta_mv2=1.0) or (
        np.isfinite(own.xi_beta_mv2) and own.xi_beta_mv2 != reward.xi_beta_mv2
    ):
        raise ValueError(f"reward {reward} is not config.reward {own} with its ξ_β resolved")
    return reward


@dataclass
class StepResult:
    states: np.ndarray
    """(B, 2, l) float32: s_{j+1}."""
    rewards: np.ndarray
    """(B,) float64: r_j."""
    done: bool
    info: dict[str, np.ndarray]


class DBSEnv:
    """Base of the two batched environments; subclasses define the action space and the reward."""

    kind: ActionKind
    problem: str
    """The control problem's name (``dbsope.problems.control_problem``)."""
    action_dtype: type[np.generic]
    """dtype of the policy actions a rollout logs (eq. 2 score vectors or eq. 12 frequency indices)."""

    def __init__(self, config: EnvConfig, reward: RewardConfig | None = None) -> None:
        self.config = config
        self.reward_config = checked_reward(config, reward)
        self.sim: Simulator | None = None
        self.tracker: StateTracker | None = None
        self.t = 0
        self.seeds = np.zeros(0, dtype=np.int64)
        self._states: np.ndarray | None = None

    @property
    def n_brains(self) -> int:
        return len(self.seeds)

    @property
    def state_shape(self) -> tuple[int, int]:
        return self.config.state_shape

    def reset(self, seeds: Sequence[int] | np.ndarray) -> np.ndarray:
        """New brains (one per integer seed), warm-up without stimulation; returns s_0, shape (B, 2, l)."""
        raw = np.asarray(seeds)
        if raw.size < 1:
            raise ValueError("reset needs at least one seed")
        if raw.dtype == object or not np.issubdtype(raw.dtype, np.integer) or (raw < 0).any():
            raise ValueError(f"seeds must be integers >= 0 (one brain each), got {raw.ravel().tolist()[:8]}")
        seeds = raw.astype(np.int64).ravel()
        self.seeds = seeds
        self.sim = make_simulator(self.config, seeds)
        self.tracker = StateTracker(len(seeds), state_period_ms=self.config.state_period_ms)
        for _ in range(self.config.warmup_windows):
            states = self.tracker.update(self.sim.run(self.config.window_ms, dbs_hz=0.0))
        self.t = 0
        self._states = states
        return states

    def step(self, actions: np.ndarray) -> StepResult:
        """Stimulate every brain for one window with ``actions`` (validated); returns s_{j+1}, r_j, done, info."""
        if self.sim is None or self.tracker is None or self._states is None:
            raise RuntimeError("call reset(seeds) before step")
        if self.t >= self.config.horizon:
            raise RuntimeError(f"the episode ended after horizon={self.config.horizon} steps; call reset(seeds)")
        stimulus, info = self._stimulus(actions)
        rec = self.sim.run(self.config.window_ms, **stimulus)
        states = self.tracker.update(rec)
        e_bar, beta_bar = window_means(states)
        rewards = self._reward(e_bar, beta_bar, info)
        self.t += 1
        self._states = states
        info.update(e_bar=e_bar, beta_bar=beta_bar, n_pulses=np.array([len(o) for o in rec.dbs_onsets_ms]))
        return StepResult(states, rewards, self.t >= self.config.horizon, info)

    def execute(self, actions: np.ndarray) -> np.ndarray:
        """The actions ``step`` executes for a batch of policy actions (``executed_actions``)."""
        return self.executed_actions(self.config, actions)

    @staticmethod
    def executed_actions(config: Any, actions: np.ndarray) -> np.ndarray:
        """What the environment of ``config`` executes of a batch of policy actions (no validation)."""
        raise NotImplementedError

    @staticmethod
    def stimulus_of(config: Any, executed: np.ndarray) -> dict[str, Any]:
        """The ``Simulator.run`` keywords that deliver a batch of executed actions."""
        raise NotImplementedError

    def reward(self, next_states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """R(s_j, u_j, s_{j+1}) for a batch (eqs. 4 / 13): next_states (B, 2, l), actions as ``step`` takes them."""
        s = np.asarray(next_states)
        if s.ndim != 3 or s.shape[1:] != self.state_shape:
            raise ValueError(
                f"next_states must have shape (B, {self.state_shape[0]}, {self.state_shape[1]}), got {s.shape}"
            )
        _, info = self._stimulus(actions, n_brains=s.shape[0])
        return self._reward(*window_means(s), info)

    def _stimulus(self, actions: np.ndarray, n_brains: int | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
        raise NotImplementedError

    def _reward(self, e_bar: np.ndarray, beta_bar: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        raise NotImplementedError


class PatternEnv(DBSEnv):
    """Pattern control (paper §3.1): actions are binary slot vectors (B, n_slots) with exactly n_pulses ones."""

    kind: ActionKind = "scores"
    problem = "pattern"
    action_dtype = np.float32
    config: PatternEnvConfig

    def __init__(self, config: PatternEnvConfig | None = None, reward: RewardConfig | None = None) -> None:
        super().__init__(config or PatternEnvConfig(), reward)
        if not isinstance(self.config, PatternEnvConfig):
            raise TypeError(f"PatternEnv needs a PatternEnvConfig, got {type(self.config).__name__}")

    @property
    def action_dim(self) -> int:
        return self.config.n_slots

    @staticmethod
    def executed_actions(config: PatternEnvConfig, actions: np.ndarray) -> np.ndarray:
        """The pulses a batch of score vectors (B, n_slots) delivers: their top-``n_pulses`` projection (eq. 2,
        ``dbsope.policy.project_scores``), int8."""
        return project_scores(actions, config.n_pulses)

    def check_pattern(self, actions: np.ndarray, n_brains: int | None = None) -> np.ndarray:
        """``actions`` as an int8 (B, n_slots) array, or a ValueError naming what is wrong."""
        n_slots, k = self.config.n_slots, self.config.n_pulses
        a = np.asarray(actions)
        B = self.n_brains if n_brains is None else n_brains
        if a.shape != (B, n_slots):
            raise ValueError(f"actions must be binary slot patterns of shape (B={B}, n_slots={n_slots}), got {a.shape}")
        if not np.all((a == 0) | (a == 1)):
            raise ValueError("actions must hold only 0 and 1 (a 1 puts a DBS pulse at the slot start)")
        counts = a.sum(axis=1)
        bad = np.flatnonzero(counts != k)
        if bad.size:
            raise ValueError(
                f"every pattern must have exactly n_pulses={k} pulses; row {int(bad[0])} has {int(counts[bad[0]])} "
                "(project score vectors with dbsope.policy.project_scores)"
            )
        return a.astype(np.int8)

    @staticmethod
    def stimulus_of(config: PatternEnvConfig, executed: np.ndarray) -> dict[str, Any]:
        """The simulator's stimulus for executed slot patterns (B, n_slots): a pulse at each 1-slot's start."""
        return {"pulse_onsets_ms": stack_onsets(executed, config.slot_ms)}

    def _stimulus(self, actions: np.ndarray, n_brains: int | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
        return self.stimulus_of(self.config, self.check_pattern(actions, n_brains)), {}

    def _reward(self, e_bar: np.ndarray, beta_bar: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        return qoc_reward(e_bar, beta_bar, self.reward_config)


class FrequencyEnv(DBSEnv):
    """Frequency control (paper §3.2): actions are indices into ``config.freqs_hz`` (B,) int."""

    kind: ActionKind = "discrete"
    problem = "frequency"
    action_dtype = np.int64
    config: FrequencyEnvConfig

    def __init__(self, config: FrequencyEnvConfig | None = None, reward: RewardConfig | None = None) -> None:
        super().__init__(config or FrequencyEnvConfig(), reward)
        if not isinstance(self.config, FrequencyEnvConfig):
            raise TypeError(f"FrequencyEnv needs a FrequencyEnvConfig, got {type(self.config).__name__}")
        self.freqs_hz = np.asarray(self.config.freqs_hz, dtype=np.float64)

    @property
    def n_actions(self) -> int:
        return len(self.freqs_hz)

    def action_of(self, freq_hz: float) -> int:
        """The action index of ``freq_hz``; a ValueError for a frequency not in ``freqs_hz``."""
        return frequency_action(freq_hz, self.config.freqs_hz)

    @staticmethod
    def executed_actions(config: FrequencyEnvConfig, actions: np.ndarray) -> np.ndarray:
        """Frequency indices execute as they are (eq. 12), as int64."""
        return np.asarray(actions).astype(np.int64)

    def check_actions(self, actions: np.ndarray, n_brains: int | None = None) -> np.ndarray:
        a = np.asarray(actions)
        B = self.n_brains if n_brains is None else n_brains
        if a.shape != (B,):
            raise ValueError(f"actions must be frequency indices of shape (B={B},), got {a.shape}")
        if not np.issubdtype(a.dtype, np.integer) or a.min() < 0 or a.max() >= self.n_actions:
            raise ValueError(
                f"actions must be integer indices in [0, {self.n_actions}) into freqs_hz={self.config.freqs_hz} "
                f"(FrequencyEnv.action_of(freq_hz) converts), got {a.tolist()}"
            )
        return a.astype(np.int64)

    @staticmethod
    def stimulus_of(config: FrequencyEnvConfig, executed: np.ndarray) -> dict[str, Any]:
        """The simulator's stimulus for executed frequency indices (B,): periodic DBS at ``freqs_hz[index]``."""
        return {"dbs_hz": np.asarray(config.freqs_hz, dtype=np.float64)[np.asarray(executed)]}

    def _stimulus(self, actions: np.ndarray, n_brains: int | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
        stimulus = self.stimulus_of(self.config, self.check_actions(actions, n_brains))
        return stimulus, {"freq_hz": stimulus["dbs_hz"]}

    def _reward(self, e_bar: np.ndarray, beta_bar: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        return frequency_reward(e_bar, beta_bar, info["freq_hz"], self.reward_config, self.config.cost_per_hz)


def frequency_action(freq_hz: float, freqs_hz: Sequence[float] = FREQUENCIES_HZ) -> int:
    """Index of ``freq_hz`` in ``freqs_hz`` (eq. 12); a ValueError listing the allowed values otherwise."""
    matches = [i for i, f in enumerate(freqs_hz) if f == freq_hz]
    if not matches:
        allowed = ", ".join(f"{f:g}" for f in freqs_hz)
        raise ValueError(
            f"freq_hz must be one of the {len(freqs_hz)} allowed frequencies ({allowed}) Hz, got {freq_hz}"
        )
    return matches[0]


def make_env(config: EnvConfig, reward: RewardConfig | None = None) -> DBSEnv:
    """The batched environment for a config: PatternEnv or FrequencyEnv (``reward``: ``checked_reward``)."""
    if isinstance(config, PatternEnvConfig):
        return PatternEnv(config, reward)
    if isinstance(config, FrequencyEnvConfig):
        return FrequencyEnv(config, reward)
    raise TypeError(f"config must be a PatternEnvConfig or FrequencyEnvConfig, got {type(config).__name__}")
