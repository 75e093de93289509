"""Edges of dbsope.ope.importance that its mutation run (docs/mutation.md) showed untested: accepted sizes and γ,
exact error messages, float64 outputs, the ESS of a single nonzero weight, the clip pass-through, T ≥ 3 for the
trajectory estimators and a policy scoring score vectors."""

from __future__ import annotations

import re
import warnings

import numpy as np
import pytest

from dbsope.data import Trajectories
from dbsope.ope import importance as imp

# Three episodes, three steps, γ = 0.5 (by hand): ρ_t ep0 = [2, 1, 4], ep1 = [1, 1, 1], ep2 = [0.5, 2, 0.5]
# ρ_{0:2} = [8, 1, 0.5];  G = r @ [1, 0.5, 0.25] with r = 1 everywhere except r[0, 2] = 4 → G = [2.5, 1.75, 1.75]
R3 = np.array([[1.0, 1.0, 4.0], [1.0, 1.0, 1.0], [1.0, 1.0, 1.0]])
MU3 = np.log(np.full((3, 3), 0.2))
PI3 = np.log(0.2 * np.array([[2.0, 1.0, 4.0], [1.0, 1.0, 1.0], [0.5, 2.0, 0.5]]))  # probabilities: at most 0.8


def test_trajectory_estimators_use_the_last_step() -> None:
    G, w = np.array([2.5, 1.75, 1.75]), np.array([8.0, 1.0, 0.5])
    assert imp.tis(R3, MU3, PI3, 0.5) == pytest.approx((w @ G) / 3, rel=1e-12)
    assert imp.wis(R3, MU3, PI3, 0.5) == pytest.approx((w @ G) / w.sum(), rel=1e-12)
    res = imp.importance_sampling(R3, MU3, PI3, 0.5, "tis")
    assert res.method == "tis" and res.ess == res.ess_per_step[-1] == pytest.approx(w.sum() ** 2 / (w**2).sum())
    assert res.ess != res.ess_per_step[1]


def test_smallest_inputs_and_gamma_bounds_are_accepted() -> None:
    one = np.zeros((1, 1))
    assert imp.pdis(one + 2.0, one, one, 0.0) == 2.0
    assert imp.wis(one + 2.0, one, one, 1.0) == 2.0
    assert imp.pdwis(np.ones((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)), 0.0) == 1.0
    assert imp.pdwis(np.ones((4, 1)), np.zeros((4, 1)), np.zeros((4, 1)), 0.5) == 1.0


@pytest.mark.parametrize(("shape", "msg"), [((0, 3), "(0, 3)"), ((3, 0), "(3, 0)"), ((3,), "(3,)")])
def test_empty_or_flat_rewards_are_refused(shape: tuple, msg: str) -> None:
    z = np.zeros(shape)
    with pytest.raises(
        ValueError, match=re.escape(f"rewards must have shape (n_episodes, T) with n, T >= 1, got {msg}")
    ):
        imp.validate_is_inputs(z, z, z, 0.5)


def test_error_messages_name_the_parameter() -> None:
    r = np.zeros((2, 2))
    with pytest.raises(ValueError, match=r"^target_logp must have the shape of rewards \(2, 2\), got \(2, 3\)$"):
        imp.validate_is_inputs(r, r, np.zeros((2, 3)), 0.5)
    with pytest.raises(ValueError, match=r"^behavior_logp must have the shape of rewards \(2, 2\), got \(1, 2\)$"):
        imp.validate_is_inputs(r, np.zeros((1, 2)), r, 0.5)
    with pytest.raises(ValueError, match=r"^rewards must be finite$"):
        imp.validate_is_inputs(r + np.nan, r, r, 0.5)
    with pytest.raises(
        ValueError, match="^" + re.escape("behavior_logp must be finite (μ(u|s) > 0 for every logged action)") + "$"
    ):
        imp.validate_is_inputs(r, r - np.inf, r, 0.5)
    with pytest.raises(
        ValueError,
        match="^" + re.escape("target_logp must be a log-probability: finite or -inf, never nan or +inf") + "$",
    ):
        imp.validate_is_inputs(r, r, r + np.inf, 0.5)
    with pytest.raises(ValueError, match=r"^gamma must be a number in \[0, 1\], got -0.1$"):
        imp.validate_is_inputs(r, r, r, -0.1)


def test_outputs_are_float64_whatever_the_input_dtype() -> None:
    r, b, p = imp.validate_is_inputs(
        np.ones((2, 2), np.int64), np.zeros((2, 2), np.int32), np.zeros((2, 2), np.int8), 1
    )
    assert r.dtype == b.dtype == p.dtype == np.float64
    lp32 = np.full((1, 4000), np.float32(-1.1))
    log_w = imp.log_cumulative_ratios(np.zeros((1, 4000), np.float32), lp32)
    assert log_w.dtype == np.float64
    assert log_w[0, -1] == pytest.approx(4000 * float(np.float32(-1.1)), rel=1e-13)  # float32 cumsum drifts by ~1e-5


def test_step_means_exact_values() -> None:
    zeros = np.zeros((2, 3))
    np.testing.assert_array_equal(imp.step_means(zeros, np.ones((2, 3)), normalize=False), [1.0, 1.0, 1.0])
    np.testing.assert_array_equal(imp.step_means(zeros, zeros, normalize=False), [0.0, 0.0, 0.0])
    got = imp.step_means(np.full((2, 3), -np.inf), np.ones((2, 3)), normalize=False)
    assert got.dtype == np.float64
    np.testing.assert_array_equal(got, [0.0, 0.0, 0.0])


def test_step_means_with_huge_weights_where_the_mean_is_zero_warns_not() -> None:
    """exp(max log ρ) overflows where the step mean is 0 anyway; that overflow is silenced (inf·0 still warns
    'invalid value', which the code leaves alone)."""
    log_w = np.array([[900.0, 1.0], [-5.0, 0.0]])
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="invalid value")
        warnings.filterwarnings("error", message="overflow")
        got = imp.step_means(log_w, np.zeros((2, 2)), normalize=False)
    np.testing.assert_array_equal(got, [0.0, 0.0])


def test_ess_is_float64_for_float32_weights() -> None:
    log_w = np.random.default_rng(0).normal(size=(500, 3)).astype(np.float32)
    got = imp.effective_sample_size(log_w)
    w = np.exp(log_w.astype(np.float64) - log_w.astype(np.float64).max(axis=0))
    assert got.dtype == np.float64
    np.testing.assert_allclose(got, w.sum(axis=0) ** 2 / (w**2).sum(axis=0), rtol=1e-12)


def test_ess_of_one_and_of_no_weight() -> None:
    np.testing.assert_array_equal(imp.effective_sample_size(np.array([[0.0, -np.inf], [-np.inf, -np.inf]])), [1.0, 0.0])
    np.testing.assert_allclose(imp.effective_sample_size(np.log(np.array([[1.0], [3.0]]))), [16 / 10])


def test_clip_reaches_every_estimator() -> None:
    clip = 0.1
    for fn, method in [(imp.pdis, "pdis"), (imp.pdwis, "pdwis"), (imp.tis, "tis"), (imp.wis, "wis")]:
        want = imp.importance_sampling(R3, MU3, PI3, 0.5, method, log_ratio_clip=clip).value
        assert fn(R3, MU3, PI3, 0.5, log_ratio_clip=clip) == want
        assert want != imp.importance_sampling(R3, MU3, PI3, 0.5, method).value


class _ScorePolicy:
    kind = "scores"

    def log_prob(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        assert actions.shape == (len(states), 3)
        return (-(actions**2).sum(axis=1) - states.sum(axis=1)).astype(np.float32)


class _BadPolicy(_ScorePolicy):
    def log_prob(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return np.zeros(len(states) + 1)


def test_target_logp_of_score_vectors() -> None:
    rng = np.random.default_rng(0)
    n, T = 2, 3
    traj = Trajectories(
        states=rng.random((n, T, 2)).astype(np.float32),
        actions=rng.random((n, T, 3)).astype(np.float32),
        rewards=np.zeros((n, T)),
        next_states=rng.random((n, T, 2)).astype(np.float32),
        behavior_logp=np.zeros((n, T)),
        policy_ids=np.zeros(n, np.int64),
        seeds=np.zeros(n, np.int64),
        gamma=0.5,
        kind="scores",
    )
    lp = imp.target_logp(traj, _ScorePolicy())
    assert lp.shape == (n, T) and lp.dtype == np.float64
    want = -(traj.actions.astype(np.float64) ** 2).sum(axis=2) - traj.states.astype(np.float64).sum(axis=2)
    np.testing.assert_allclose(lp, want, rtol=1e-6)
    with pytest.raises(ValueError, match=re.escape("policy.log_prob must return shape (6,), got (7,)")):
        imp.target_logp(traj, _BadPolicy())

    class _Discrete:
        kind = "discrete"

    with pytest.raises(ValueError, match="policy kind 'discrete' does not match the data's kind 'scores'"):
        imp.target_logp(traj, _Discrete())  # type: ignore[arg-type]
    np.testing.assert_array_equal(imp.flat_states(traj.states), traj.states.reshape(6, 2))


_R = np.array([[1.0, 1.0]])
_MU = np.array([[0.5, 0.5]])  # log-densities of continuous (score) actions: > 0 is allowed with log_density
_PI = np.array([[0.5 + np.log(2.0), 0.5]])  # ρ_0 = 2, ρ_1 = 1: cumulative weights 2, 2


@pytest.mark.parametrize(
    ("name", "expected"),
    [("pdis", 2.0 + 0.5 * 2.0), ("pdwis", 1.0 + 0.5), ("tis", 2.0 * 1.5), ("wis", 1.5), ("importance_sampling", 1.5)],
)
def test_log_densities_only_with_log_density(name: str, expected: float) -> None:
    """Positive log-probabilities are refused unless ``log_density=True``; then each estimator gives its value by
    hand (γ = 0.5, one episode of rewards 1, 1 with cumulative weights 2, 2; the default method is PDWIS)."""
    fn = getattr(imp, name)
    with pytest.raises(ValueError, match=r"behavior_logp must be log-probabilities <= 0 .*pass log_density=True"):
        fn(_R, _MU, _PI, 0.5)
    got = fn(_R, _MU, _PI, 0.5, log_density=True)
    assert (got.value if name == "importance_sampling" else got) == pytest.approx(expected, rel=1e-12)


def test_validate_is_inputs_refuses_positive_log_probabilities_by_default() -> None:
    msg = (
        "behavior_logp must be log-probabilities <= 0 (probabilities <= 1), got a maximum of 0.5; pass "
        "log_density=True for log-densities of continuous actions"
    )
    with pytest.raises(ValueError, match="^" + re.escape(msg) + "$"):
        imp.validate_is_inputs(_R, _MU, _PI, 0.5)
    msg = msg.replace("behavior_logp", "target_logp").replace("0.5;", "0.693147;")
    with pytest.raises(ValueError, match="^" + re.escape(msg) + "$"):
        imp.validate_is_inputs(_R, _MU - 0.5, _PI - 0.5, 0.5)
    r, b, p = imp.validate_is_inputs(_R, _MU, _PI, 0.5, log_density=True)
    np.testing.assert_array_equal(p, _PI)


def test_log_probabilities_up_to_the_tolerance_are_accepted() -> None:
    """A log-probability exactly ``LOGP_TOLERANCE`` above 0 (rounding of a probability 1) is accepted."""
    at = np.full((1, 2), imp.LOGP_TOLERANCE)
    assert imp.pdis(_R, at, at, 0.5) == pytest.approx(1.5)


@pytest.mark.parametrize("gamma", ["half", None, [0.5]])
def test_gamma_that_is_not_a_number_is_refused(gamma) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match="^" + re.escape(f"gamma must be a number in [0, 1], got {gamma!r}") + "$"):
        imp.validate_is_inputs(_R, _MU - 2.0, _PI - 2.0, gamma)


def test_ess_of_a_step_whose_weights_are_all_zero_is_zero() -> None:
    """Step 1 has every weight 0 (log-weight -inf) among 64 episodes: ESS 0 there, 64 at the equal-weight step 0."""
    log_w = np.zeros((64, 3))
    log_w[:, 1:] = -np.inf
    np.testing.assert_array_equal(imp.effective_sample_size(log_w), [64.0, 0.0, 0.0])
