"""Reports: markdown tables with the paper's numbers beside ours, JSON with every figure, PNG plots,
and the issue's acceptance orderings checked on the results."""
from __future__ import annotations

import json
import math
from pathlib import Path

from cbc_ros.core.cbc.registry import DEFAULT

# The paper's Table I.  (A): conventional baselines (one figure for all rows), CBC (noise-free, noisy).
PAPER_A_BASELINES = {"2D": {"bottom": 19.5, "all fix": 38.9}, "3D": {"bottom": 13.9, "all fix": 29.5}}
PAPER_A = {
    "2D": {"same": {"paper_diag": (2.0, 5.4), "paper_block": (2.8, 10.5)},
           "diff1": {"paper_diag": (8.6, 11.3), "paper_block": (12.3, 20.2)},
           "diff2": {"paper_diag": (5.2, 6.5), "paper_block": (4.6, 12.6)}},
    "3D": {"same": {"paper_diag": (6.7, 7.4), "paper_block": (7.2, 33.0)},
           "diff1": {"paper_diag": (7.3, 23.8), "paper_block": (9.4, 35.1)},
           "diff2": {"paper_diag": (5.9, 6.4), "paper_block": (6.5, 15.7)}},
}
# (B): all nodes %, needle tip %, all nodes mm, needle tip mm.
PAPER_B = {"only bone": (309.4, 349.4, 19.2, 21.5), "all": (17.4, 31.9, 1.1, 2.0),
           "paper_diag": (15.8, 17.8, 1.0, 1.1), "paper_block": (25.1, 19.1, 1.5, 1.2)}
B_KEYS = ("all_pct", "tip_pct", "all_mm", "tip_mm")


def cell(ours, paper=None, digits: int = 1) -> str:
    """``ours (paper)`` or just ``ours``; '-' for a missing figure."""
    if ours is None or (isinstance(ours, float) and math.isnan(ours)):
        return "-"
    s = f"{ours:.{digits}f}"
    return s if paper is None else f"{s} ({paper:.{digits}f})"


def table_a_markdown(tables: dict) -> str:
    """Table I(A) for the phantoms in ``tables`` ({'2D': result, '3D': result}); paper in brackets."""
    some = next(iter(tables.values()))
    ests = list(next(iter(some["rows"].values()))["clean"])
    bases = list(next(iter(some["rows"].values()))["baselines"])
    head = ["", "row"] + bases + [f"{e} clean" for e in ests] + [f"{e} noisy" for e in ests]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for dim, res in tables.items():
        for row, r in res["rows"].items():
            paper = PAPER_A.get(dim, {}).get(row, {})
            vals = [cell(r["baselines"][b], PAPER_A_BASELINES.get(dim, {}).get(b)) for b in bases]
            vals += [cell(r["clean"].get(e), paper.get(e, (None, None))[0]) for e in ests]
            vals += [cell(r["noisy"].get(e, {}).get("mean"), paper.get(e, (None, None))[1]) for e in ests]
            lines.append(f"| {dim} | {row} | " + " | ".join(vals) + " |")
    return "\n".join(lines)


def table_b_markdown(res: dict) -> str:
    """Table I(B) for the pelvis; paper in brackets."""
    lines = ["| method | all nodes % | needle tip % | all nodes mm | needle tip mm |", "|---|---|---|---|---|"]
    for name, r in res["methods"].items():
        paper = PAPER_B.get(name, (None,) * 4)
        lines.append(f"| {name} | " + " | ".join(cell(r[k], p) for k, p in zip(B_KEYS, paper)) + " |")
    return "\n".join(lines)


def fig3_markdown(res: dict) -> str:
    """Noisy mean error (%) against M, one table per row."""
    out = []
    for row, r in res["rows"].items():
        ests = list(r["noisy"])
        base = ", ".join(f"{b} {v:.1f}" for b, v in r["baselines"].items())
        out.append(f"**{row}** (noisy, mean of {res['trials']}; conventional: {base})\n")
        out.append("| M | " + " | ".join(ests) + " |")
        out.append("|---|" + "---|" * len(ests))
        for k, M in enumerate(res["M"]):
            out.append(f"| {M} | " + " | ".join(cell(r["noisy"][e]["mean"][k]) for e in ests) + " |")
        out.append("")
    return "\n".join(out)


def acceptance(tables: dict, pelvis: dict | None, default: str = DEFAULT) -> list:
    """The issue's orderings: list of ``{"criterion", "passed", "detail"}``."""
    checks = []
    for dim, res in tables.items():
        for row, r in res["rows"].items():
            best = min(r["baselines"].values())
            d = r["clean"].get("paper_diag")
            if d is not None:
                checks.append(_check(f"{dim} {row}: paper_diag noise-free < both baselines", d < best,
                                     f"paper_diag {d:.2f} vs best baseline {best:.2f}"))
            for kind in ("clean", "noisy"):
                v = r[kind].get(default)
                v = v["mean"] if isinstance(v, dict) else v
                if v is not None:
                    checks.append(_check(f"{dim} {row}: default {default} {kind} < every baseline", v < best,
                                         f"{default} {v:.2f} vs best baseline {best:.2f}"))
    if pelvis:
        m = pelvis["methods"]
        base = [m[b] for b in ("only bone", "all") if b in m]
        best_tip = min(b["tip_pct"] for b in base)
        if "paper_diag" in m:
            t = m["paper_diag"]["tip_pct"]
            checks.append(_check("pelvis: paper_diag tip <= 0.6 x better baseline", t <= 0.6 * best_tip,
                                 f"paper_diag tip {t:.2f} % vs 0.6 x {best_tip:.2f} % = {0.6 * best_tip:.2f} %"))
        if default in m:
            for key in ("all_pct", "tip_pct"):
                v, best = m[default][key], min(b[key] for b in base)
                checks.append(_check(f"pelvis {key}: default {default} < every baseline", v < best,
                                     f"{default} {v:.2f} vs best baseline {best:.2f}"))
    return checks


def _check(name, ok, detail):
    return {"criterion": name, "passed": bool(ok), "detail": detail}


def acceptance_markdown(checks: list) -> str:
    """A bullet list of the acceptance checks."""
    return "\n".join(f"- {'PASS' if c['passed'] else 'FAIL'}: {c['criterion']} ({c['detail']})" for c in checks)


def write_json(path: Path, data) -> None:
    """Write ``data`` as indented JSON (atomically)."""
    tmp = Path(f"{path}.tmp")
    tmp.write_text(json.dumps(data, indent=1, default=_jsonable), encoding="utf-8")
    tmp.replace(path)


def _jsonable(x):
    if hasattr(x, "tolist"):
        return x.tolist()
    return str(x)


def differences(tables: dict, pelvis: dict | None, fraction: float = 1 / 3) -> list:
    """Figures differing from the paper's by more than ``fraction`` of the paper's figure:
    ``[{"where", "ours", "paper"}]`` (docs/results.md explains each)."""
    out = []

    def add(where, ours, paper):
        if ours is not None and paper is not None and abs(ours - paper) > fraction * abs(paper):
            out.append({"where": where, "ours": float(ours), "paper": paper})

    for dim, res in tables.items():
        for row, r in res["rows"].items():
            for b, v in r["baselines"].items():
                add(f"{dim} {row} {b}", v, PAPER_A_BASELINES.get(dim, {}).get(b))
            for e, (clean, noisy) in PAPER_A.get(dim, {}).get(row, {}).items():
                add(f"{dim} {row} {e} clean", r["clean"].get(e), clean)
                add(f"{dim} {row} {e} noisy", r["noisy"].get(e, {}).get("mean"), noisy)
    if pelvis:
        for name, paper in PAPER_B.items():
            if name in pelvis["methods"]:
                for key, p in zip(B_KEYS, paper):
                    add(f"pelvis {name} {key}", pelvis["methods"][name][key], p)
    return out


def differences_markdown(diffs: list) -> str:
    """A bullet list of :func:`differences`."""
    return "\n".join(f"- {d['where']}: ours {d['ours']:.1f}, paper {d['paper']:.1f}" for d in diffs) or "- none"
