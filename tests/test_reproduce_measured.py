"""The timed-run report (``benchmarks/reproduce_measured.py``): it reads the stage and notebook times ``dbsope
reproduce`` prints and GNU time's totals, folds the cost model's stages into the command's, and pairs verdict rows
by claim."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import reproduce_measured as rm  # noqa: E402

LOG = (
    "dbsope reproduce: profile paper, precision float32, data /tmp/d, backend processes; stages [...]\n"
    "stages:   0%|          | 0/429840.0 [00:00<?, ?brain-s/s]\rstages:  10%| | 1/2 [00:01<00:01]\n"
    "stages:  37%|███▋      | 160800.0/429840.0 [30:44<51:26, 87.17brain-s/s, controllers]"
    "  stage controllers: 2148.5 s wall (≤ 165,440 brain-s planned); ETA of the remaining stages ≤ 90.0 min\n"
    "tasks:  50%|█ | 1/2 [00:02<00:02]\r  stage ope_pattern: 2300.0 s wall (≤ 110,760 brain-s planned); ETA ≤ 1 min\n"
    "  fig02_neuron_activity: ok in 20.5 s\n"
    "  fig05_pattern_search: ok in 610.0 s\n"
    "  fig09_ope_pattern: FAILED: a cell raised\n"
    "dbsope reproduce: 2/3 notebooks ok in 5100 s; failed: ['fig09_ope_pattern']\n"
)

GNU_TIME = """\tCommand being timed: "dbsope reproduce --profile paper"
\tUser time (seconds): 9000.50
\tSystem time (seconds): 99.50
\tPercent of CPU this job got: 178%
\tElapsed (wall clock) time (h:mm:ss or m:ss): 2:25:03
\tMaximum resident set size (kbytes): 2097152
\tExit status: 0
"""


def test_parse_log_reads_stages_notebooks_failures_and_total() -> None:
    log = rm.parse_log(LOG)
    assert log.stage_wall_s == {"controllers": 2148.5, "ope_pattern": 2300.0}
    assert log.notebook_wall_s == {"fig02_neuron_activity": 20.5, "fig05_pattern_search": 610.0}
    assert log.failed_notebooks == ["fig09_ope_pattern"]
    assert (log.notebooks_ok, log.total_wall_s) == ((2, 3), 5100.0)


def test_parse_gnu_time_h_mm_ss_and_m_ss() -> None:
    t = rm.parse_gnu_time(GNU_TIME)
    assert t["wall_s"] == 2 * 3600 + 25 * 60 + 3
    assert (t["user_cpu_s"], t["system_cpu_s"], t["max_rss_gib"]) == (9000.5, 99.5, 2.0)
    assert rm.parse_gnu_time(GNU_TIME.replace("2:25:03", "1:02.50"))["wall_s"] == 62.5
    with pytest.raises(ValueError, match="GNU time"):
        rm.parse_gnu_time("Exit status: 0\n")


def test_predicted_stage_wall_spans_first_start_to_last_end_and_folds_calibration() -> None:
    # calibration 0-1, controllers 1-11 and 1-6 (2 workers), ope 11-14 and 11-12
    walls = rm.predicted_stage_wall_s(
        [1.0, 10.0, 5.0, 3.0, 1.0],
        ["calibration", "controllers", "controllers", "ope", "ope"],
        [0.0, 1.0, 1.0, 11.0, 11.0],
    )
    assert walls == {"controllers": 11.0, "ope": 3.0}


def test_model_prediction_matches_the_cost_model_whole_run() -> None:
    root = Path(__file__).resolve().parents[1]
    rates = root / "benchmarks/results/reproduce_cost_float32.json"
    speedups = [str(root / "benchmarks/results/estimator_speedups_2026-12-16.json")]
    m = rm.model_prediction(str(rates), speedups, 2)
    import reproduce_cost as rc

    r = rc.rates_from_json(json.loads(rates.read_text())["rates"])
    r.estimator_speedup = rc.parse_speedups(speedups)
    whole = rc.predict(rc.paper_plan("paper", False), r, [2])["wall_s"]["barrier"]["2"]
    assert m["wall_s"] == pytest.approx(whole, rel=1e-12)
    # under barriers the stages run one after another, so their walls add up to the whole run's
    assert sum(m["stage_wall_s"].values()) == pytest.approx(whole, rel=1e-9)
    assert set(m["stage_wall_s"]) == {"controllers", "ope_pattern", "ope_frequency", "ope_rl", "notebooks"}


def _sidecar(path: Path, rows: list[tuple[str, str]]) -> None:
    path.write_text(json.dumps({"verdict": [{"claim": c, "status": s, "this_run": f"{c} {s}"} for c, s in rows]}))


def test_compare_verdicts_pairs_rows_by_claim_and_lists_missing(tmp_path: Path) -> None:
    ref, run = tmp_path / "ref", tmp_path / "run"
    ref.mkdir()
    run.mkdir()
    _sidecar(ref / "fig02.json", [("a", "holds"), ("b", "partly")])
    _sidecar(run / "fig02.json", [("b", "holds"), ("a", "holds")])
    _sidecar(ref / "fig09.json", [("c", "holds")])
    (ref / "fig07_learning_curves.json").write_text(json.dumps({"panels": []}))  # no verdict: not compared
    fig08 = {"claims": [{"claim": "d", "this_run": "x", "verdict": "holds"}]}  # Fig. 8's shape
    (ref / "fig08.json").write_text(json.dumps(fig08))
    (run / "fig08.json").write_text(json.dumps(fig08))
    # the pattern search's shape, its claim quoting the run's own threshold
    search = {"verdict": [{"claim": "e below 9.89 mV²", "this run": "y", "verdict": "partly"}]}
    (ref / "fig05s.json").write_text(json.dumps(search))
    other = {"verdict": [{"claim": "e below 10.07 mV²", "this run": "z", "verdict": "holds"}]}
    (run / "fig05s.json").write_text(json.dumps(other))
    pairs, missing = rm.compare_verdicts(ref, run)
    assert [(p.figure, p.claim, p.reference, p.run) for p in pairs] == [
        ("fig02", "a", "holds", "holds"),
        ("fig02", "b", "partly", "holds"),
        ("fig05s", "e below 9.89 mV²", "partly", "holds"),
        ("fig08", "d", "holds", "holds"),
    ]
    assert pairs[2].run_this_run == "z"
    assert missing == ["fig09"]
    text = rm.report(rm.parse_log(LOG), rm.parse_gnu_time(GNU_TIME), None, pairs, missing, 2)
    assert "verdicts as in the reference figures: 2 of 4" in text
    assert "'b': reference partly" in text
    assert "3-h goal MET" in text
