"""Print the markdown table of docs/mutation.md from the driver's score files: per module, mutants, the sample,
killed/run before and after, and the surviving mutants' diffs.

    python tests/mutation/report.py --before a.json b.json ... --after c.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def _load(files: list[str]) -> dict[str, dict]:
    """Per module, the entries of every file summed (disjoint samples of one module add up)."""
    out: dict[str, dict] = {}
    for f in files:
        for e in json.loads(Path(f).read_text()):
            m = out.setdefault(
                e["module"],
                {"n_mutants": e["n_mutants"], "killed": 0, "n_run": 0, "survived": [], "diffs": {}, "samples": []},
            )
            m["killed"] += e["killed"]
            m["n_run"] += e["n_run"]
            m["survived"] += e["survived"]
            m["diffs"].update(e.get("diffs", {}))
            m["samples"].append(e.get("sample"))
    for m in out.values():
        m["score"] = m["killed"] / m["n_run"] if m["n_run"] else float("nan")
    return out


def _diff(text: str) -> str:
    return "; ".join(ln[1:].strip() for ln in text.splitlines() if ln[:1] == "+" and not ln.startswith("+++"))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--before", nargs="+", required=True)
    ap.add_argument("--after", nargs="+", required=True)
    a = ap.parse_args()
    before, after = _load(a.before), _load(a.after)
    print("| module | mutants | run | killed before | score before | killed after | score after | survivors after |")
    print("|---|---|---|---|---|---|---|---|")
    for mod, b in before.items():
        x = after.get(mod, {})
        run = "all" if None in b["samples"] else "sample of " + " + ".join(str(n) for n in b["samples"])
        print(
            f"| `{mod}` | {b['n_mutants']} | {run} | {b['killed']}/{b['n_run']} | {b['score']:.2f} | "
            f"{x.get('killed', '–')}/{x.get('n_run', '–')} | {x.get('score', float('nan')):.2f} | "
            f"{len(x.get('survived', []))} |"
        )
    print()
    for mod, x in after.items():
        if x.get("survived"):
            print(f"\n#### `{mod}`\n")
            for name in x["survived"]:
                print(f"- `{name.split('.')[-1]}`: `{_diff(x['diffs'].get(name, ''))}`")


if __name__ == "__main__":
    main()
