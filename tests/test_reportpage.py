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
