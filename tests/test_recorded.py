"""A recorded trial as the figures read it (server/figures/recorded.py): a folder written by
``hrn run``, the text of a samples.csv, a server's REST API; every quantity by name, and a
clear error for everything else. No drawing here (tests/test_figures.py draws)."""

from __future__ import annotations

import json
import shutil
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from server import headless
from server.figures import recorded
from server.figures.recorded import FigureError, Recorded, fetch, from_csv, load, trial_label
from server.metrics import from_rows
from server.rows import RowLayout
from server.scenario import Scenario
from tests.servers import FAST


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One second of FAST, as hrn run writes it."""
    out = tmp_path_factory.mktemp("run") / "fast-run"
    s = Scenario.parse({**FAST, "sim": {**FAST["sim"], "duration": 1.0}})
    headless.write(headless.run(s), out)
    return out


def copy(folder: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(folder, tmp_path / "copy"))


def test_every_quantity_is_read_by_its_column_name(folder: Path) -> None:
    trial = load(folder)
    summary = json.loads((folder / "summary.json").read_text())
    header = (folder / "samples.csv").read_text().splitlines()[0].split(",")
    rows = np.loadtxt(folder / "samples.csv", delimiter=",", skiprows=1)
    col = {name: rows[:, i] for i, name in enumerate(header)}
    assert trial.n == 6 and trial.layout == RowLayout(6) and trial.label == "fast"
    assert trial.scenario == summary["scenario"] and trial.metrics == summary["metrics"]
    np.testing.assert_array_equal(trial.t, col["t"])
    np.testing.assert_array_equal(trial.z, np.stack([col["z_x"], col["z_y"]], axis=1))
    np.testing.assert_array_equal(trial.u, np.stack([col["uh_x"], col["uh_y"]], axis=1))
    q = np.stack([np.stack([col[f"q{i}_x"], col[f"q{i}_y"]], axis=1) for i in range(1, 7)], 1)
    np.testing.assert_array_equal(trial.q, q)
    np.testing.assert_array_equal(trial.storage, col["S_rob"] + col["S_ch"])
    np.testing.assert_array_equal(trial.supply, col["W"])
    assert trial.s0 == summary["metrics"]["s0"]
    np.testing.assert_array_equal(trial.q_r, [2.3, 1.4])
    assert trial.tolerance == 0.05 and trial.accessible == list(
        summary["scenario"]["robots"]["accessible"]
    )
    error = np.array(
        [max(np.hypot(*(q[k, i] - [2.3, 1.4])) for i in range(6)) for k in range(len(q))]
    )
    np.testing.assert_allclose(trial.error, error, rtol=1e-12)


def test_without_measures_the_summary_is_measured_from_the_rows(folder: Path) -> None:
    trial = load(folder)
    bare = Recorded(trial.rows, {"scenario": trial.scenario}, "bare")
    assert bare.metrics == from_rows(trial.rows, 6, trial.q_r, 0.05, 0.01)
    assert bare.metrics["arrival_time"] == trial.metrics["arrival_time"]
    assert bare.s0 == trial.storage[0]  # no s0 in the summary: the first row's S
    odd = Recorded(trial.rows, {"scenario": trial.scenario, "metrics": {"s0": "x"}}, "odd")
    assert odd.s0 == trial.storage[0]
    whole = Recorded(trial.rows, {"scenario": trial.scenario, "metrics": {"s0": 2}}, "int")
    assert whole.s0 == 2.0


def test_the_text_of_a_csv_gives_the_same_trial(folder: Path) -> None:
    trial = load(folder, label="mine")
    text = (folder / "samples.csv").read_bytes()
    for samples in (text, text.decode()):
        again = from_csv(samples, dict(trial.summary), "x")
        np.testing.assert_array_equal(again.rows, trial.rows)
        assert again.label == "x"
    assert trial.label == "mine"
    one = from_csv(b"\n".join(text.splitlines()[:2]) + b"\n", dict(trial.summary), "one")
    assert one.rows.shape == (1, RowLayout(6).width)


def test_a_samples_file_finds_its_summary_beside_it(folder: Path) -> None:
    trial = load(folder / "samples.csv")
    np.testing.assert_array_equal(trial.rows, load(folder).rows)
    assert trial.label == "fast"


def test_a_trial_without_a_name_is_named_after_its_folder(folder: Path, tmp_path: Path) -> None:
    c = copy(folder, tmp_path)
    data = json.loads((c / "summary.json").read_text())
    data["scenario"]["name"] = ""
    (c / "summary.json").write_text(json.dumps(data))
    assert load(c).label == "copy"


@pytest.mark.parametrize(
    ("setup", "message"),
    [
        ("missing", "missing: no such folder (expected one with samples.csv and summary.json)"),
        ("no-samples", "copy: no samples.csv here (hrn run --out {c} writes one)"),
        ("no-summary", "copy: no summary.json beside samples.csv (hrn run writes both)"),
        ("bad-json", "summary.json: not valid JSON: Expecting property name"),
        ("a-list", "summary.json: expected a JSON object, got list"),
        ("letters", "samples.csv: not a samples.csv of numbers:"),
        ("no-rows", "copy: samples.csv has no rows: nothing to draw"),
        (
            "wrong-header",
            "fast: samples.csv header does not match 6 robots: column 2 is 'zx', expected 'z_x'",
        ),
        (
            "short-header",
            "fast: samples have 31 columns, but the scenario's 6 robots need 32 "
            "(server.export.columns(6))",
        ),
        (
            "no-scenario",
            "copy: summary.json has no 'scenario' table (the resolved scenario that hrn run and "
            "the server write)",
        ),
        ("no-count", "fast: summary.json has no scenario.robots.count"),
        ("bad-count", "fast: summary.json has no scenario.robots.count"),
    ],
)
def test_bad_input_says_what_is_wrong(
    folder: Path, tmp_path: Path, setup: str, message: str
) -> None:
    c = tmp_path / "missing" if setup == "missing" else copy(folder, tmp_path)
    summary, samples = c / "summary.json", c / "samples.csv"
    data = json.loads((folder / "summary.json").read_text())
    text = (folder / "samples.csv").read_text()
    if setup == "no-samples":
        samples.unlink()
    elif setup == "no-summary":
        summary.unlink()
    elif setup == "bad-json":
        summary.write_text("{not json")
    elif setup == "a-list":
        summary.write_text("[1, 2]")
    elif setup == "letters":
        samples.write_text(text.replace("\n0", "\nx", 1))
    elif setup == "no-rows":
        samples.write_text(text.splitlines()[0] + "\n")
    elif setup == "wrong-header":
        samples.write_text(text.replace("z_x", "zx", 1))
    elif setup == "short-header":
        samples.write_text("\n".join(",".join(line.split(",")[:-1]) for line in text.splitlines()))
    elif setup == "no-scenario":
        summary.write_text(json.dumps({"metrics": {}}))
    elif setup == "no-count":
        del data["scenario"]["robots"]["count"]
        summary.write_text(json.dumps(data))
    elif setup == "bad-count":
        data["scenario"]["robots"]["count"] = "six"
        summary.write_text(json.dumps(data))
    with pytest.raises(FigureError) as info:
        load(c)
    assert message.format(c=c) in str(info.value)


def test_a_header_of_other_names_or_count_is_refused(folder: Path) -> None:
    trial = load(folder)
    text = (folder / "samples.csv").read_text()
    with pytest.raises(FigureError) as info:
        from_csv("x," + text, dict(trial.summary), "lab")
    assert str(info.value).startswith("lab: samples.csv must start with a header 't,z_x,z_y,...'")
    long = "x" * 70 + "\n" + text.split("\n", 1)[1]
    with pytest.raises(FigureError) as info:
        from_csv(long, dict(trial.summary), "lab")
    assert str(info.value).endswith("got " + repr("x" * 60))
    with pytest.raises(FigureError, match=r"lab: samples\.csv has no rows"):
        from_csv(text.splitlines()[0] + "\n\n", dict(trial.summary), "lab")
    cols = text.splitlines()[0].split(",")
    renamed = ",".join([*cols[:-1], "V"]) + "\n" + "\n".join(text.splitlines()[1:])
    with pytest.raises(FigureError, match="column 32 is 'V', expected 'W'"):
        from_csv(renamed, dict(trial.summary), "lab")
    wide = np.zeros((2, 3))
    with pytest.raises(FigureError, match="samples have 3 columns, but the scenario's 6 robots"):
        Recorded(wide, dict(trial.summary), "lab")
    with pytest.raises(FigureError, match="samples have 32 columns"):
        Recorded(np.zeros((2, 2, 32)), dict(trial.summary), "lab")
    with pytest.raises(FigureError, match=r"robots\.count"):
        Recorded(trial.rows, {"scenario": {"robots": None}}, "lab")


def test_a_trial_label_names_condition_and_participant() -> None:
    assert trial_label("fast", "p01", "delay", "0123456789ab") == "delay, p01"
    assert trial_label("fast", "p01", None, "0123456789ab") == "p01"
    assert trial_label("fast", None, "delay", "0123456789ab") == "delay"
    assert trial_label("fast", "", None, "0123456789ab") == "fast 0123456789ab"


# -- from a server: its REST API, on a loopback server of the test's own ----------------------


@pytest.fixture
def api(folder: Path) -> Iterator[tuple[str, dict[str, Any]]]:
    """A loopback HTTP server that answers as hrn serve does for one trial; ``state`` says
    what the trial's view holds and which paths fail."""
    state: dict[str, Any] = {
        "view": {"scenario": "fast", "participant": "p01", "condition": "delay"},
        "fail": {},
        "seen": [],
    }
    state["files"] = files = {
        "/api/trials/0123456789ab/summary.json": (folder / "summary.json").read_bytes(),
        "/api/trials/0123456789ab/samples.csv": (folder / "samples.csv").read_bytes(),
    }

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            state["seen"].append((self.path, self.headers.get("Authorization")))
            if self.path in state["fail"]:
                code, body = state["fail"][self.path]
                self.send_response(code)
                self.end_headers()
                self.wfile.write(body)
                return
            if self.path == "/api/trials/0123456789ab":
                body = json.dumps(state["view"]).encode()
            else:
                body = files[self.path]
            self.send_response(200)
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args: Any) -> None:
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=server.serve_forever, args=(0.02,), daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/", state
    finally:
        server.shutdown()
        server.server_close()
        thread.join(5)


def test_a_trial_is_fetched_with_the_token(api: tuple[str, dict[str, Any]], folder: Path) -> None:
    url, state = api
    trial = fetch(url, "secret", "0123456789ab")
    np.testing.assert_array_equal(trial.rows, load(folder).rows)
    assert trial.label == "delay, p01"
    assert state["seen"] == [
        ("/api/trials/0123456789ab", "Bearer secret"),
        ("/api/trials/0123456789ab/summary.json", "Bearer secret"),
        ("/api/trials/0123456789ab/samples.csv", "Bearer secret"),
    ]
    state["view"] = {"scenario": None}
    assert fetch(url, "secret", "0123456789ab").label == "fast 0123456789ab"
    state["view"] = {"scenario": "named"}
    assert fetch(url, "secret", "0123456789ab").label == "named 0123456789ab"


def test_a_refusal_by_the_server_is_said_with_its_detail(api: tuple[str, dict[str, Any]]) -> None:
    url, state = api
    state["fail"]["/api/trials/0123456789ab"] = (404, b'{"detail": "no trial 0123456789ab"}')
    with pytest.raises(FigureError) as info:
        fetch(url, "secret", "0123456789ab")
    assert str(info.value) == (
        f"{url.rstrip('/')}: trial 0123456789ab: the trial: HTTP 404: no trial 0123456789ab"
    )
    state["fail"] = {"/api/trials/0123456789ab/samples.csv": (401, b"not json at all")}
    with pytest.raises(FigureError) as info:
        fetch(url, "secret", "0123456789ab")
    assert str(info.value).endswith("trial 0123456789ab: samples.csv: HTTP 401: not json at all")
    state["fail"] = {"/api/trials/0123456789ab/summary.json": (403, b"[1]")}
    with pytest.raises(FigureError, match=r"summary\.json: HTTP 403: \[1\]"):
        fetch(url, "secret", "0123456789ab")
    # JSON without a detail: the body as it came; bytes that are no UTF-8: replaced.
    state["fail"] = {"/api/trials/0123456789ab": (500, b'{"error": "boom"}')}
    with pytest.raises(FigureError) as info:
        fetch(url, "secret", "0123456789ab")
    assert str(info.value).endswith('the trial: HTTP 500: {"error": "boom"}')
    state["fail"] = {"/api/trials/0123456789ab": (502, b"bad \xff gateway")}
    with pytest.raises(FigureError) as info:
        fetch(url, "secret", "0123456789ab")
    assert str(info.value).endswith("the trial: HTTP 502: bad \ufffd gateway")


def test_a_server_trial_without_any_name_is_named_by_its_id(
    api: tuple[str, dict[str, Any]], folder: Path
) -> None:
    url, state = api
    summary = json.loads((folder / "summary.json").read_text())
    summary["scenario"]["name"] = ""
    state["files"]["/api/trials/0123456789ab/summary.json"] = json.dumps(summary).encode()
    state["view"] = {"scenario": None}
    assert fetch(url, "secret", "0123456789ab").label == "0123456789ab 0123456789ab"


def test_a_server_that_never_answers_is_given_up_on() -> None:
    import socket

    with socket.socket() as sock:  # listens, never accepts: the request waits for an answer
        sock.bind(("127.0.0.1", 0))
        sock.listen(1)
        url = f"http://127.0.0.1:{sock.getsockname()[1]}"
        # a FigureError, which hrn plot prints as its error, never a traceback
        with pytest.raises(FigureError, match=r"did not answer within 0.2 s \(the trial\)"):
            fetch(url, "x", "0123456789ab", timeout=0.2)


def test_a_fetch_refuses_what_is_no_trial_id_and_an_unreachable_server() -> None:
    with pytest.raises(FigureError) as info:
        fetch("http://127.0.0.1:9", "x", "nope")
    assert str(info.value) == "trial id: expected 12 hex digits, got 'nope'"
    with pytest.raises(FigureError, match=r"^http://127.0.0.1:9: cannot reach the server: "):
        fetch("http://127.0.0.1:9/", "x", "0123456789ab", timeout=5)
    assert recorded.TRIAL_ID.fullmatch("0123456789ab") and not recorded.TRIAL_ID.fullmatch("ABC")
