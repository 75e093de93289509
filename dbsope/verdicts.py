"""The verdict that closes every figure notebook: the paper's claim, this run's numbers, and whether it holds.

A notebook builds its ``Verdict`` rows from the figure's sidecar (the numbers it plotted, as written to
``<name>.json``), stores them in the sidecar under ``"verdict"`` and displays a ``VerdictTable`` as its last output;
Jupyter and nbconvert render it as an HTML table (Markdown and plain text as fallbacks)::

    from dbsope import verdicts
    table = verdicts.VerdictTable("Fig. 2", verdicts.fig02(plotting.jsonable(sidecar)), profile)
    sidecar["verdict"] = table.to_sidecar()
    plotting.save_figure(fig, "fig02_neuron_activity", sidecar, figures_dir)
    display(table)

Statuses: ``holds``, ``partly`` (part of the claim, or the claim at part of the sizes/visits, holds), ``does not
hold`` and ``undetermined`` (a number the claim compares is undefined, e.g. a rank correlation of equal values);
each row says in ``criterion`` how its status was decided. The figure-specific rules for Figs. 2, 7 and 11 are
here; Figs. 5-6 and 9-10 keep theirs next to their shared drawing code (``dbsope.experiments.biomarker_figure``,
``dbsope.experiments.ope_figure``).
"""

from __future__ import annotations

import html
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

from dbsope.versions import check_precision

HOLDS, PARTLY, DOES_NOT_HOLD, UNDETERMINED = "holds", "partly", "does not hold", "undetermined"
STATUSES: tuple[str, ...] = (HOLDS, PARTLY, DOES_NOT_HOLD, UNDETERMINED)
TABLE_CLASS = "dbsope-verdict"
"""The HTML class of every rendered verdict table (``tests/test_rendered_notebooks.py`` looks for it)."""
_COLOURS = {HOLDS: "#1a7f37", PARTLY: "#9a6700", DOES_NOT_HOLD: "#cf222e", UNDETERMINED: "#57606a"}


@dataclass(frozen=True)
class Verdict:
    """One claim of the paper checked on this run."""

    claim: str
    """The paper's claim, in a sentence (with its section or figure)."""
    this_run: str
    """This run's numbers that decide it."""
    status: str
    """One of ``STATUSES``."""
    criterion: str = ""
    """How ``status`` follows from the numbers."""

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ValueError(f"status must be one of {list(STATUSES)}, got {self.status!r}")


def from_count(n_holding: int, n: int) -> str:
    """``holds`` when all ``n`` cases hold, ``does not hold`` when none does, else ``partly``."""
    if n < 1 or not 0 <= n_holding <= n:
        raise ValueError(f"need 0 <= n_holding <= n and n >= 1, got {n_holding} of {n}")
    return HOLDS if n_holding == n else DOES_NOT_HOLD if n_holding == 0 else PARTLY


def level_status(value: float, healthy_limit: float, threshold: float) -> str:
    """A biomarker against "reduced to healthy levels": ``holds`` at or below ``healthy_limit``, ``partly`` at or
    below the MDP's threshold (ξ_e or ξ_β), else ``does not hold``."""
    return HOLDS if value <= healthy_limit else PARTLY if value <= threshold else DOES_NOT_HOLD


def precision_note(precision: str) -> str:
    """The sentence a figure's verdict and closing note carry when its artifacts are the opt-in float32 kernel's
    (docs/reproduction.md §Fast reproduction); "" for the float64 default."""
    check_precision(precision)
    if precision == "float64":
        return ""
    return (
        " Float32 replicate: every simulated artifact comes from the opt-in float32 kernel, a statistical "
        "replicate of the float64 run, not its numbers."
    )


class VerdictTable:
    """The rendered verdict of one figure (HTML in Jupyter and nbconvert, Markdown and plain text as fallbacks)."""

    def __init__(self, figure: str, rows: Sequence[Verdict], profile: str, precision: str = "float64") -> None:
        if not rows:
            raise ValueError(f"{figure}: a verdict table needs at least one row")
        precision_note(precision)
        self.figure, self.rows, self.profile, self.precision = figure, tuple(rows), profile, precision

    def caption(self) -> str:
        text = f"{self.figure}: the paper's claims checked on this run ({self.profile} profile)." + precision_note(
            self.precision
        )
        if self.profile != "paper":
            text += (
                " Smoke-profile sizes exercise the code only: these statuses say nothing about the paper; "
                "the paper profile answers them."
            )
        return text

    def to_sidecar(self) -> list[dict[str, str]]:
        return [asdict(r) for r in self.rows]

    def _repr_html_(self) -> str:
        head = "".join(f"<th style='text-align:left'>{h}</th>" for h in ("paper's claim", "this run", "verdict"))
        body = "".join(
            f"<tr><td style='text-align:left'>{html.escape(r.claim)}</td>"
            f"<td style='text-align:left'>{html.escape(r.this_run)}"
            + (f"<br><small>{html.escape(r.criterion)}</small>" if r.criterion else "")
            + f"</td><td style='text-align:left;color:{_COLOURS[r.status]};font-weight:bold'>{r.status}</td></tr>"
            for r in self.rows
        )
        return (
            f"<table class='{TABLE_CLASS}'><caption style='text-align:left'>{html.escape(self.caption())}"
            f"</caption><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"
        )

    def _repr_markdown_(self) -> str:
        def cell(text: str) -> str:
            return text.replace("|", "\\|").replace("\n", " ")

        lines = [f"**{cell(self.caption())}**", "", "| paper's claim | this run | verdict |", "|---|---|---|"]
        lines += [
            f"| {cell(r.claim)} | {cell(r.this_run)}"
            + (f" ({cell(r.criterion)})" if r.criterion else "")
            + f" | **{r.status}** |"
            for r in self.rows
        ]
        return "\n".join(lines)

    def __repr__(self) -> str:
        return "\n".join([self.caption(), *(f"- {r.claim} -- {r.this_run}: {r.status.upper()}" for r in self.rows)])


def fig02(sidecar: Mapping[str, Any]) -> list[Verdict]:
    """Fig. 2 / §2.1.1: PD without DBS shows erroneous TH relay and exaggerated GPi beta; 180 Hz DBS corrects the
    TH relay; GPi fires faster under DBS than in a healthy brain. ξ_e = 0.1 is the MDP's EI threshold."""
    p = sidecar["panels"]
    h, pd, dbs = p["healthy"], p["pd"], p["pd_dbs"]
    xi_e = 0.1
    hz = dbs["dbs_hz"]
    return [
        Verdict(
            "PD without DBS: erroneous TH relay of the SMC pulses (EI far above healthy)",
            f"EI {pd['ei']:.2f} (PD) vs {h['ei']:.2f} (healthy)",
            HOLDS if pd["ei"] > xi_e >= h["ei"] else DOES_NOT_HOLD,
            "holds when PD > ξ_e = 0.1 ≥ healthy",
        ),
        Verdict(
            "PD without DBS: GPi beta power exaggerated",
            f"β {pd['beta_mv2']:.2f} mV² (PD) vs {h['beta_mv2']:.2f} mV² (healthy)",
            HOLDS
            if pd["beta_mv2"] > 2 * h["beta_mv2"]
            else PARTLY
            if pd["beta_mv2"] > h["beta_mv2"]
            else DOES_NOT_HOLD,
            "holds above twice healthy, partly above healthy",
        ),
        Verdict(
            f"periodic DBS at {hz:g} Hz corrects the erroneous TH activations",
            f"EI {dbs['ei']:.2f} with DBS vs {pd['ei']:.2f} without",
            HOLDS if dbs["ei"] <= xi_e else PARTLY if dbs["ei"] < pd["ei"] else DOES_NOT_HOLD,
            "holds at EI ≤ ξ_e = 0.1, partly when only lower than without DBS",
        ),
        Verdict(
            f"GPi fires faster under {hz:g} Hz DBS than in a healthy brain",
            f"GPi {dbs['rates_hz']['gpi']:.0f} Hz with DBS vs {h['rates_hz']['gpi']:.0f} Hz healthy",
            HOLDS if dbs["rates_hz"]["gpi"] > h["rates_hz"]["gpi"] else DOES_NOT_HOLD,
        ),
    ]


def fig07(sidecar: Mapping[str, Any]) -> list[Verdict]:
    """Fig. 7 / §3: the pattern controller (45 Hz average) corrects most erroneous TH and GPi activity; the
    frequency controller does so below 180 Hz (75 Hz in the paper's example); the pattern controller reaches
    acceptable EI and β at a lower pulse rate than the frequency controller."""
    rows, out = sidecar["rows"], []
    ok: dict[str, bool] = {}
    hz: dict[str, float] = {}
    for key, r in sorted(rows.items(), key=lambda kv: kv[0] != "pattern"):
        xi_e, xi_b = r["reward_in_force"]["xi_e"], r["reward_in_force"]["xi_beta_mv2"]
        e, b = _mean(r["window_e_bar"]), _mean(r["window_beta_bar_mv2"])
        hz[key] = _mean(r["window_pulse_hz"])
        ok[key] = e <= xi_e and b <= xi_b
        n = (e <= xi_e) + (b <= xi_b)
        out.append(
            Verdict(
                f"the RL {key} controller corrects most erroneous activity (§3, Fig. 7)",
                f"ē {e:.3f} (ξ_e {xi_e:g}), β̄ {b:.2f} mV² (ξ_β {xi_b:.2f}) at {hz[key]:.0f} Hz "
                "mean, "
                f"one PD brain, {len(r['window_e_bar'])} windows",
                from_count(n, 2),
                "holds when both window means are under their thresholds, partly when one is",
            )
        )
    if "frequency" in rows:
        out.append(
            Verdict(
                "the frequency controller stimulates well below 180 Hz (75 Hz in the paper's example)",
                f"{hz['frequency']:.0f} Hz mean over the {len(rows['frequency']['window_e_bar'])} windows shown",
                HOLDS if hz["frequency"] < 180 else DOES_NOT_HOLD,
            )
        )
    if {"pattern", "frequency"} <= set(rows):
        better = ok["pattern"] and hz["pattern"] < hz["frequency"]
        out.append(
            Verdict(
                "pattern control reaches acceptable EI and β at a lower pulse rate than frequency control",
                f"pattern {'meets' if ok['pattern'] else 'misses'} the thresholds at {hz['pattern']:.0f} "
                f"Hz; frequency {'meets' if ok['frequency'] else 'misses'} them at {hz['frequency']:.0f} Hz",
                HOLDS if better else DOES_NOT_HOLD,
            )
        )
    return out


def fig07_learning(sidecar: Mapping[str, Any]) -> list[Verdict]:
    """Fig. 7's companion (§5.1's training): the trained controllers beat no DBS and periodic 45 Hz on held-out
    brains, and training improves them (mean return of the last 10 episodes above the first 10)."""
    out = []
    for problem, s in sidecar["problems"].items():
        ev = s["evaluation"]
        names = list(s["curves"])
        best = ev[s["best"]]["return_discounted"]
        base = max(ev["no DBS"]["return_discounted"], ev["periodic 45 Hz"]["return_discounted"])
        out.append(
            Verdict(
                f"{problem} control: the trained controllers beat no DBS and periodic 45 Hz (held out)",
                f"best final controller {best:.2f} vs {base:.2f} (better of the two baselines); "
                f"180 Hz {ev['periodic 180 Hz']['return_discounted']:.2f}",
                from_count(sum(ev[n]["return_discounted"] > base for n in names), len(names)),
                f"counted over the {len(names)} configs",
            )
        )
        gains = {
            n: _mean(s["curves"][n]["return_discounted"][-10:]) - _mean(s["curves"][n]["return_discounted"][:10])
            for n in names
        }
        out.append(
            Verdict(
                f"{problem} control: training improves the controllers",
                "mean discounted return, last 10 minus first 10 episodes: "
                + ", ".join(f"{n} {g:+.2f}" for n, g in gains.items()),
                from_count(sum(g > 0 for g in gains.values()), len(gains)),
                f"counted over the {len(names)} configs",
            )
        )
    return out


def fig11(sidecar: Mapping[str, Any]) -> list[Verdict]:
    """Fig. 11 / §5.2: the OPE-guided DQN beats the random-candidate baseline at every visit from episode 25 on."""
    c = sidecar.get("claim_check")
    if not c:
        raise ValueError("Fig. 11's verdict needs the claim check of both methods (ope and random)")
    above = c["visits_above"]
    status = (
        HOLDS
        if c["above_at_every_visit"]
        else PARTLY
        if c["paired_mean_diff"] > 0 and c["paired_p_two_sided"] < 0.05
        else DOES_NOT_HOLD
    )
    out = [
        Verdict(
            f"the OPE-guided return is above the random-candidate baseline at every visit from episode "
            f"{c['from_episode']} on (§5.2)",
            f"{above} of {c['n_visits']} visits above; paired over {len(c['seeds'])} seeds "
            f"{c['paired_mean_diff']:+.2f} ± {c['paired_std_diff']:.2f}, p = {c['paired_p_two_sided']:.2g}",
            status,
            "holds at every visit; partly when the paired mean difference is > 0 at p < 0.05",
        )
    ]
    for method, g in sidecar.get("regret", {}).items():
        chosen = _mean([_mean(seed) for seed in g["per_seed"]])
        uniform = _mean([_mean(seed) for seed in g["uniform_per_seed"]])
        out.append(
            Verdict(
                "(beyond the paper) the OPE selection beats a uniform pick among the same candidates",
                f"{method}: mean regret {chosen:.2f} vs {uniform:.2f} uniform; truly best chosen in "
                f"{g['chosen_best_fraction']:.0%}",
                HOLDS if chosen < uniform else DOES_NOT_HOLD,
            )
        )
    return out


def _mean(values: Sequence[Any]) -> float:
    finite = [float(v) for v in values if v is not None]
    if not finite:
        raise ValueError("no finite values to average")
    return sum(finite) / len(finite)
