"""ξ_β calibration (mdp.md §4) as a cached, verified artifact; run on the synthetic simulator (fast)."""

from __future__ import annotations

import numpy as np
import pytest

from dbsope import cache
from dbsope.envs import FrequencyEnv, FrequencyEnvConfig
from dbsope.envs import calibration as cal_mod
from dbsope.envs.calibration import CalibrationConfig, calibrated_xi_beta, load_or_calibrate, resolved_reward
from dbsope.io import ChecksumError

CFG = CalibrationConfig(n_brains=5, n_windows=4, simulator="synthetic", seed=3)


def test_midpoint_stored_and_reloaded(tmp_path) -> None:
    cal = load_or_calibrate(CFG, data_dir=tmp_path)
    assert cal.healthy_beta_bar.shape == (5, 4) and cal.pd_beta_bar.shape == (5, 4)
    assert cal.xi_beta_mv2 == pytest.approx(0.5 * (cal.healthy_beta_bar.mean() + cal.pd_beta_bar.mean()))
    # Synthetic brains: healthy GPi ~0.5-mV 20-Hz oscillation, PD ~5 mV: the threshold lies strictly between.
    assert cal.healthy_beta_bar.max() < cal.xi_beta_mv2 < cal.pd_beta_bar.min()
    cal_mod._MEMO.clear()
    again = load_or_calibrate(CFG, data_dir=tmp_path)
    assert again.xi_beta_mv2 == cal.xi_beta_mv2
    np.testing.assert_array_equal(again.pd_beta_bar, cal.pd_beta_bar)
    art = cache.load(cal_mod.ARTIFACT_KIND, CFG, data_dir=tmp_path, code_version=cal_mod.code_version(CFG))
    assert art.json("calibration.json")["n_windows_per_condition"] == 20


def test_tampered_artifact_is_detected(tmp_path) -> None:
    load_or_calibrate(CFG, data_dir=tmp_path)
    cal_mod._MEMO.clear()
    art = cache.load(cal_mod.ARTIFACT_KIND, CFG, data_dir=tmp_path, code_version=cal_mod.code_version(CFG))
    (art.path / "windows.npz").write_bytes(b"not the data")
    with pytest.raises(ChecksumError):
        load_or_calibrate(CFG, data_dir=tmp_path)


def test_env_takes_xi_beta_resolved_at_the_edge(tmp_path) -> None:
    """An environment never calibrates: a NaN ξ_β is an error until the caller resolves it with its data dir."""
    cfg = FrequencyEnvConfig(simulator="synthetic")
    with pytest.raises(ValueError, match="xi_beta_mv2 is NaN"):
        FrequencyEnv(cfg)
    env = FrequencyEnv(cfg, resolved_reward(cfg, tmp_path))
    assert np.isfinite(env.reward_config.xi_beta_mv2)
    assert env.reward_config.xi_beta_mv2 == calibrated_xi_beta(cfg, tmp_path)


def test_needs_twenty_windows() -> None:
    with pytest.raises(ValueError, match=">= 20 windows"):
        CalibrationConfig(n_brains=4, n_windows=4)
