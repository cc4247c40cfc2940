"""The study report's page: the numbers of :func:`server.report.analyse` and a figure per
measure in, one self-contained HTML page out (inline style, figures as ``data:`` PNGs, no
script but the JSON block ``<script type="application/json" id="report-data">`` that
carries the numbers; every user text escaped).
"""

from __future__ import annotations

import html
import json
from collections.abc import Mapping, Sequence
from typing import Any

#: What a table shows for an undefined number.
DASH = "-"

STYLE = """
body { font: 14px/1.45 system-ui, sans-serif; margin: 2em auto; max-width: 62em; color: #222;
       padding: 0 1em; }
h1 { font-size: 1.6em; } h2 { font-size: 1.25em; margin-top: 2em; border-bottom: 1px solid #ddd; }
table { border-collapse: collapse; margin: 0.6em 0 1em; }
th, td { padding: 0.2em 0.7em; border-bottom: 1px solid #eee; text-align: right; }
th:first-child, td:first-child { text-align: left; }
.limits { background: #fff6e0; border-left: 4px solid #e6a700; padding: 0.5em 1em; }
img { max-width: 100%; }
.muted { color: #777; }
"""


def fmt(v: Any, digits: int = 4) -> str:
    """A number for the page: 4 significant digits, a dash when undefined."""
    if v is None:
        return DASH
    if isinstance(v, int) and not isinstance(v, bool):
        return str(v)
    return f"{float(v):.{digits}g}"


def _ci(d: Mapping[str, Any]) -> str:
    return DASH if d["ci"] is None else f"[{fmt(d['ci'][0])}, {fmt(d['ci'][1])}]"


def _table(head: Sequence[str], body: Sequence[Sequence[str]]) -> str:
    h = "".join(f"<th>{html.escape(c)}</th>" for c in head)
    rows = "".join(
        "<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in body
    )
    return f"<table><thead><tr>{h}</tr></thead><tbody>{rows}</tbody></table>"


def _measure(name: str, m: Mapping[str, Any], figure: str | None, ci: str) -> str:
    unit = f" [{m['unit']}]" if m["unit"] else ""
    parts = [f'<h2 id="m-{html.escape(name)}">{html.escape(name)}{html.escape(unit)}</h2>']
    parts.append(
        _table(
            ["condition", "n", "mean", ci, "median"],
            [
                [c, str(d["n"]), fmt(d["mean"]), _ci(d), fmt(d["median"])]
                for c, d in m["conditions"].items()
            ],
        )
    )
    if m["paired"]:
        parts.append("<h3>Within participants</h3>")
        parts.append(
            _table(
                [
                    "difference",
                    "pairs",
                    "mean",
                    ci,
                    "median",
                    "Wilcoxon W",
                    "p",
                ],
                [
                    [
                        f"{p['b']} - {p['a']}",
                        str(p["difference"]["n"]),
                        fmt(p["difference"]["mean"]),
                        _ci(p["difference"]),
                        fmt(p["difference"]["median"]),
                        fmt(p["wilcoxon"]["statistic"]) if p["wilcoxon"] else DASH,
                        fmt(p["wilcoxon"]["p"], 3) if p["wilcoxon"] else (p["note"] or DASH),
                    ]
                    for p in m["paired"]
                ],
            )
        )
    if m["positions"]:
        conds = list(m["conditions"])
        parts.append("<h3>By position in the session (order effects)</h3>")
        parts.append(
            _table(
                ["position", "n", "mean", ci, *(f"mean, {c}" for c in conds)],
                [
                    [
                        str(p["position"]),
                        str(p["n"]),
                        fmt(p["mean"]),
                        _ci(p),
                        *(fmt(p["conditions"][c]) for c in conds),
                    ]
                    for p in m["positions"]
                ],
            )
        )
    if figure:
        parts.append(
            f'<img alt="{html.escape(name)}: per participant, per condition, by position" '
            f'src="data:image/png;base64,{figure}">'
        )
    return "\n".join(parts)


def render(numbers: Mapping[str, Any], figures: Mapping[str, str] | None = None) -> str:
    """The report page: ``numbers`` from :func:`analyse`, ``figures`` a base64 PNG per
    measure. Self-contained: no script, style sheet or image from anywhere else."""
    figures = figures or {}
    title = numbers["title"] or "Study report"
    data = json.dumps(numbers, allow_nan=False).replace("<", "\\u003c")
    lim = "".join(f"<li>{html.escape(t)}</li>" for t in numbers["limits"])
    orders = numbers["orders"]
    overview = _table(
        ["", ""],
        [
            ["conditions", ", ".join(numbers["conditions"])],
            ["sessions", str(numbers["sessions"])],
            ["participants analysed", str(numbers["participants"])],
            ["trials (practice, interrupted, repeats included)", str(numbers["trials"])],
            ["trials analysed (finished, not practice, latest attempt)", str(numbers["analysed"])],
            ["practice trials", str(numbers["practice"])],
            ["interrupted trials", str(numbers["interrupted"])],
            ["repeats", str(numbers["repeated"])],
            ["scripted sessions", str(numbers["scripted_sessions"])],
            *([f"order {k or '(none)'}", str(v)] for k, v in orders["counts"].items()),
        ],
    )
    ci = f"{numbers['confidence']:.0%} CI"
    body = "\n".join(_measure(k, v, figures.get(k), ci) for k, v in numbers["measures"].items())
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<title>{html.escape(title)}</title>
<style>{STYLE}</style></head>
<body>
<h1>{html.escape(title)}</h1>
<p class="muted">Finished, non-practice trials; each participant's mean over repetitions in the
paired comparisons; {numbers["confidence"]:.0%} intervals of the mean (Student's t); two-sided
Wilcoxon signed-rank tests (scipy.stats.wilcoxon) from {numbers["min_pairs"]} pairs.</p>
{overview}
<h2>What this report cannot conclude</h2>
<ul class="limits">{lim or "<li>Nothing the checks found.</li>"}</ul>
{body}
<script type="application/json" id="report-data">{data}</script>
</body></html>
"""
