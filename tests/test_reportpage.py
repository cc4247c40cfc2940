"""The report's page: self-contained, user text escaped, its numbers in a JSON block that
reads back as :func:`server.report.analyse` made them, the tables showing those numbers."""

from __future__ import annotations

import base64
import json
import re
import statistics

from server import report, reportpage
from tests.test_report import A, B, crossover, table


def test_the_page_is_self_contained_and_carries_its_numbers() -> None:
    rows = [{**r, "condition": "<b>a&b</b>" if r["condition"] == "a" else "b"}
            for r in crossover(A, B)]  # fmt: skip
    page = report.report(table(rows), title="Delay </script> & me", items=["sure"])
    assert page.startswith("<!doctype html>")
    # Nothing from elsewhere: no external script, style, image or link.
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:|//)""", page)
    assert "<link" not in page and "<script src" not in page
    imgs = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)
    assert len(imgs) == 4  # one figure per measure
    assert all(base64.b64decode(i)[:8] == b"\x89PNG\r\n\x1a\n" for i in imgs)
    # User text is escaped, and cannot end the JSON block early.
    assert "<b>a&b</b>" not in page and "&lt;b&gt;a&amp;b&lt;/b&gt;" in page
    assert page.count("</script>") == 1
    block = re.search(
        r'<script type="application/json" id="report-data">(.*?)</script>', page, re.S
    )
    assert block is not None
    data = json.loads(block.group(1))
    assert data == json.loads(json.dumps(report.analyse(
        table(rows), title="Delay </script> & me", items=["sure"])))  # fmt: skip
    assert data["title"] == "Delay </script> & me"
    for limit in data["limits"]:
        assert limit.replace("&", "&amp;").replace("'", "&#x27;") in page


def test_numbers_on_the_page() -> None:
    assert [reportpage.fmt(v) for v in (None, 3, 0.123456, 1234567.0, 2.0)] == [
        "-", "3", "0.1235", "1.235e+06", "2"]  # fmt: skip
    page = report.report(table(crossover(A, B)), ["a", "b"], figures=False)
    assert "<img" not in page
    mean_a = f"{statistics.fmean(A):.4g}"
    assert f"<td>a</td><td>7</td><td>{mean_a}</td>" in page
    assert "<td>b - a</td><td>7</td>" in page


def test_a_studys_page_has_its_figures() -> None:
    from server.study import Study

    doc = {
        "name": "s",
        "title": "T",
        "consent": "ok",
        "conditions": [{"name": "a", "scenario": "fast"}, {"name": "b", "scenario": "fast"}],
        "design": {"order": "latin-square"},
    }
    page = report.of_study(table(crossover(A, B)), Study.model_validate(doc))
    # arrival_time, input_variation, tlx_raw (the study has no item "sure" of its own).
    assert page.count('src="data:image/png;base64,') == 3


def test_every_table_shows_its_numbers_under_its_headings() -> None:
    """What a reader sees, cell by cell: the overview, a measure's three tables, the
    limits; undefined numbers as a dash."""
    rows = crossover(A, B)
    rows[1] = {**rows[1], "state": "interrupted"}  # p00's a: out, so 6 pairs, one interrupted
    nums = report.analyse(table(rows), ["a", "b"], [["a", "b"], ["b", "a"]])
    nums["measures"]["arrival_time"]["paired"].append(
        {"a": "b", "b": "a", "pairs": [], "wilcoxon": None, "note": "a note",
         "difference": report.describe([4.0])}
    )  # fmt: skip
    page = reportpage.render(nums)
    m = nums["measures"]["arrival_time"]
    a, b = m["conditions"]["a"], m["conditions"]["b"]
    (pair, extra) = m["paired"]
    d, w = pair["difference"], pair["wilcoxon"]
    pos = m["positions"]
    f = reportpage.fmt
    expected = [
        "<title>Study report</title>",
        "<h1>Study report</h1>",
        "<tr><td>conditions</td><td>a, b</td></tr>",
        "<tr><td>sessions</td><td>7</td></tr>",
        "<tr><td>participants analysed</td><td>7</td></tr>",
        "<tr><td>trials (practice, interrupted, repeats included)</td><td>21</td></tr>",
        "<tr><td>trials analysed (finished, not practice, latest attempt)</td><td>13</td></tr>",
        "<tr><td>practice trials</td><td>7</td></tr>",
        "<tr><td>interrupted trials</td><td>1</td></tr>",
        "<tr><td>repeats</td><td>0</td></tr>",
        "<tr><td>scripted sessions</td><td>0</td></tr>",
        "".join(
            f"<tr><td>order {k}</td><td>{v}</td></tr>" for k, v in nums["orders"]["counts"].items()
        ),
        "<h2>What this report cannot conclude</h2>",
        '<h2 id="m-arrival_time">arrival_time [s]</h2>',
        '<h2 id="m-tlx_raw">tlx_raw</h2>',
        "<thead><tr><th>condition</th><th>n</th><th>mean</th><th>95% CI</th><th>median</th>"
        "</tr></thead>",
        f"<tr><td>a</td><td>6</td><td>{f(a['mean'])}</td>"
        f"<td>[{f(a['ci'][0])}, {f(a['ci'][1])}]</td><td>{f(a['median'])}</td></tr>",
        f"<tr><td>b</td><td>7</td><td>{f(b['mean'])}</td>",
        "<h3>Within participants</h3>",
        "<thead><tr><th>difference</th><th>pairs</th><th>mean</th><th>95% CI</th>"
        "<th>median</th><th>Wilcoxon W</th><th>p</th></tr></thead>",
        f"<tr><td>b - a</td><td>6</td><td>{f(d['mean'])}</td>"
        f"<td>[{f(d['ci'][0])}, {f(d['ci'][1])}]</td><td>{f(d['median'])}</td>"
        f"<td>{f(w['statistic'])}</td><td>{f(w['p'], 3)}</td></tr>",
        "<tr><td>a - b</td><td>1</td><td>4</td><td>-</td><td>4</td><td>-</td><td>a note</td></tr>",
        "<h3>By position in the session (order effects)</h3>",
        "<thead><tr><th>position</th><th>n</th><th>mean</th><th>95% CI</th><th>mean, a</th>"
        "<th>mean, b</th></tr></thead>",
        f"<tr><td>1</td><td>{pos[0]['n']}</td><td>{f(pos[0]['mean'])}</td>"
        f"<td>[{f(pos[0]['ci'][0])}, {f(pos[0]['ci'][1])}]</td>"
        f"<td>{f(pos[0]['conditions']['a'])}</td><td>{f(pos[0]['conditions']['b'])}</td></tr>",
        "95% intervals of the mean",
        "from 6 pairs.</p>",
    ]
    for fragment in expected:
        assert fragment in page, fragment
    assert extra["note"] == "a note"
    lim = "".join(f"<li>{t.replace(chr(39), '&#x27;')}</li>" for t in nums["limits"])
    assert f'<ul class="limits">{lim}</ul>' in page
    assert "\n" + '<h2 id="m-input_variation">' in page
    calm = report.analyse(table(crossover(A[:6], B[:6])), ["a", "b"], [["a", "b"], ["b", "a"]])
    page = reportpage.render({**calm, "title": "Mine"})
    assert '<ul class="limits"><li>Nothing the checks found.</li></ul>' in page
    assert "<title>Mine</title>" in page and "Study report" not in page
    assert "<tr><td>order a b</td><td>3</td></tr>" in page
    data = page.split('id="report-data">')[1].split("</script>")[0]
    assert json.loads(data) == json.loads(json.dumps(calm | {"title": "Mine"}))
    assert reportpage.fmt(True) == "1"
