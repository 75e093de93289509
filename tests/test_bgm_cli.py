"""``dbsope simulate`` (issue 2, CLI): the JSON object's fields and the errors for bad input."""

from __future__ import annotations

import json

import pytest

from dbsope.cli import main


def test_simulate_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert (
        main(
            [
                "simulate",
                "--condition",
                "pd",
                "--dbs-hz",
                "180",
                "--duration-ms",
                "600",
                "--brains",
                "2",
                "--seed",
                "4",
                "--json",
            ]
        )
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    assert out["implementation"] == "kernel" and out["brains"] == 2 and len(out["ei"]) == 2
    assert set(out["rates_hz"]) == {"th", "stn", "gpe", "gpi"}
    assert all(r == pytest.approx(180.0, abs=2) for r in out["rates_hz"]["stn"]), "STN must lock 1:1 to 180 Hz DBS"
    assert all(b is not None and b >= 0 for b in out["beta_mv2"]) and out["wall_s"] > 0


def test_simulate_table(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", "--condition", "healthy", "--duration-ms", "300", "--brains", "2"]) == 0
    text = capsys.readouterr().out
    assert "gpi Hz" in text and "mean" in text


@pytest.mark.parametrize(
    "argv,message",
    [
        (["--condition", "parkinson", "--duration-ms", "10"], "invalid choice: 'parkinson'"),
        (["--condition", "pd", "--duration-ms", "0"], "--duration-ms must be > 0"),
        (["--condition", "pd", "--duration-ms", "10", "--dbs-hz", "1200"], r"--dbs-hz must be in \[0, 1000\) Hz"),
        (["--condition", "pd", "--duration-ms", "10", "--brains", "0"], "--brains must be >= 1"),
    ],
)
def test_simulate_bad_input(argv: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["simulate", *argv])
    assert exc.value.code == 2
    assert pytest.importorskip("re").search(message, capsys.readouterr().err)
