"""``hrn study`` and the dataset routes against a real server, with the issue's test:
headless sessions through ``hrn operate SESSION_URL`` for 6 participants, whose report's
numbers are recomputed here from trials.csv alone."""

from __future__ import annotations

import csv
import io
import json
import re
import statistics
import subprocess
import sys
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from scipy import stats

from server.cli import main
from tests.servers import TOKEN, Live, thread_server

#: A quick study on the test servers' kinematic ``fast`` scenario: a direct coupling
#: against a 0.5 s delay, 1 s trials, a practice, NASA-TLX after each trial, one Likert item.
STUDY: dict[str, Any] = {
    "name": "pilot",
    "title": "Delay pilot",
    "consent": "You will steer simulated robots.",
    "instructions": ["Drag the blue dot onto the red one."],
    "conditions": [
        {
            "name": "no-delay",
            "scenario": "fast",
            "overrides": {"channel.kind": "direct", "channel.delay": 0.0, "sim.duration": 1.0},
        },
        {
            "name": "delay",
            "scenario": "fast",
            "overrides": {"channel.delay": 0.5, "sim.duration": 1.0},
        },
    ],
    "design": {"order": "latin-square", "practice": "no-delay", "seed": 1},
    "questionnaires": [
        {
            "after": "trial",
            "nasa_tlx": True,
            "items": [{"kind": "likert", "name": "sure", "label": "How sure?", "points": 5}],
        }
    ],
}
PARTICIPANTS = 6


@dataclass
class Ran:
    live: Live
    sessions: list[dict[str, Any]]
    trials_csv: str


def report_data(page: str) -> dict[str, Any]:
    m = re.search(r'<script type="application/json" id="report-data">(.*?)</script>', page, re.S)
    assert m is not None, "no report-data block"
    data: dict[str, Any] = json.loads(m.group(1))
    return data


def answers_of(i: int) -> dict[str, int]:
    return {"mental": 5 * i, "effort": 90 - 5 * i, "sure": 1 + i % 5}


def operate(url: str, gain: float, answers: dict[str, int]) -> subprocess.Popen[str]:
    """``hrn operate SESSION_URL`` in its own process."""
    return subprocess.Popen(
        [sys.executable, "-m", "server", "operate", url,
         "--operator", f"proportional:gain={gain}", "--answers", json.dumps(answers)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )  # fmt: skip


@pytest.fixture(scope="module")
def ran(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Ran]:
    """A server with the pilot study and 6 sessions walked by ``hrn operate`` processes,
    in parallel, each with its own operator gain and TLX answers."""
    tmp = tmp_path_factory.mktemp("studycli")
    with thread_server(tmp) as live:
        r = live.http.post("/api/studies", json=STUDY)
        assert r.status_code == 201, r.text
        sessions, procs = [], []
        for i in range(PARTICIPANTS):
            r = live.http.post("/api/studies/pilot/sessions", json={"participant": f"p{i:02d}"})
            assert r.status_code == 201, r.text
            sessions.append(r.json())
            answers = answers_of(i)
            procs.append(operate(r.json()["session_url"], 0.5 + 0.5 * i, answers))
        try:
            for p in procs:
                out, _ = p.communicate(timeout=180)
                assert p.returncode == 0, out
                assert '"state":"finished"' in out.splitlines()[-1], out
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
                    p.communicate()
        r = live.http.get("/api/studies/pilot/trials.csv")
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
        yield Ran(live, sessions, r.text)


def test_six_operated_sessions_give_a_report_whose_numbers_trials_csv_gives(ran: Ran) -> None:
    rows = list(csv.DictReader(io.StringIO(ran.trials_csv)))
    assert len(rows) == PARTICIPANTS * 3  # a practice and two trials each
    assert all(r["scripted"] == "true" and r["state"] == "finished" for r in rows)
    assert sum(r["practice"] == "true" for r in rows) == PARTICIPANTS
    r = ran.live.http.get("/api/studies/pilot/report")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert "img-src data:" in r.headers["content-security-policy"]
    data = report_data(r.text)
    assert data["title"] == "Delay pilot" and data["conditions"] == ["no-delay", "delay"]
    assert data["analysed"] == 2 * PARTICIPANTS and data["scripted_sessions"] == PARTICIPANTS
    # Balanced assignment: the two Williams rows 3 times each.
    assert data["orders"] == {
        "counts": {"no-delay delay": 3, "delay no-delay": 3},
        "design": ["no-delay delay", "delay no-delay"],
        "balanced": True,
    }
    trials = [r for r in rows if r["practice"] == "false"]
    checked = 0
    for measure in ("input_integral", "input_variation", "final_max_error", "final_z_error",
                    "passivity_excess", "tlx_mental", "tlx_effort", "tlx_raw", "sure"):  # fmt: skip
        got = data["measures"][measure]
        value = {(r["participant"], r["condition"]): float(r[measure]) for r in trials}
        for cond in ("no-delay", "delay"):
            vs = [v for (_, c), v in value.items() if c == cond]
            assert got["conditions"][cond]["n"] == PARTICIPANTS
            assert got["conditions"][cond]["mean"] == pytest.approx(statistics.fmean(vs), rel=1e-12)
            assert got["conditions"][cond]["median"] == pytest.approx(statistics.median(vs))
        people = sorted({p for p, _ in value})
        diffs = [value[p, "delay"] - value[p, "no-delay"] for p in people]
        (pair,) = got["paired"]
        assert (pair["a"], pair["b"]) == ("no-delay", "delay")
        assert [x["participant"] for x in pair["pairs"]] == people
        assert [x["difference"] for x in pair["pairs"]] == pytest.approx(diffs, rel=1e-12)
        assert pair["difference"]["mean"] == pytest.approx(statistics.fmean(diffs), rel=1e-12)
        if any(diffs):
            p = float(stats.wilcoxon(diffs).pvalue)
            assert pair["wilcoxon"]["p"] == pytest.approx(p, rel=1e-12), measure
            checked += 1
        else:  # the same answers after both trials of a session
            assert pair["wilcoxon"] is None
    assert checked >= 5
    print(f"\n{checked} Wilcoxon tests recomputed from trials.csv; report {len(r.text)} bytes")


def test_the_dataset_zip_of_the_operated_sessions(ran: Ran) -> None:
    r = ran.live.http.get("/api/studies/pilot/dataset.zip")
    assert r.status_code == 200 and r.headers["content-type"] == "application/zip"
    z = zipfile.ZipFile(io.BytesIO(r.content))
    names = z.namelist()
    assert z.read("trials.csv").decode() == ran.trials_csv
    assert len([n for n in names if n.endswith("/samples.csv")]) == PARTICIPANTS * 3
    sessions = list(csv.DictReader(io.StringIO(z.read("sessions.csv").decode())))
    assert sorted(s["id"] for s in sessions) == sorted(s["id"] for s in ran.sessions)
    assert {s["state"] for s in sessions} == {"finished"}
    answers = list(csv.DictReader(io.StringIO(z.read("answers.csv").decode())))
    assert len(answers) == PARTICIPANTS * 3 * 7
    assert "pilot" in z.read("study.toml").decode()
    pkg = json.loads(z.read("datapackage.json"))
    fields = [f["name"] for f in pkg["resources"][0]["schema"]["fields"]]
    assert fields == ran.trials_csv.splitlines()[0].split(",")


def test_a_study_with_no_file_and_no_session_is_404(ran: Ran) -> None:
    for route in ("trials.csv", "dataset.zip", "report"):
        r = ran.live.http.get(f"/api/studies/nothing/{route}")
        assert r.status_code == 404 and "no study named 'nothing'" in r.json()["detail"]
    r = ran.live.http.get("/api/studies/pilot/report", headers={"Authorization": "Bearer x"})
    assert r.status_code == 403


def cli(capsys: pytest.CaptureFixture[str], ran: Ran, *argv: str) -> tuple[int, str, str]:
    code = main(["study", *argv, "--server", ran.live.base, "--token", TOKEN])
    out, err = capsys.readouterr()
    return code, out, err


def test_hrn_study_validate(ran: Ran, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import tomli_w

    good = tmp_path / "good.toml"
    good.write_text(tomli_w.dumps({**STUDY, "name": "other"}), encoding="utf-8")
    code, out, _ = cli(capsys, ran, "validate", str(good))
    assert code == 0 and "good.toml: ok" in out and "no-delay, delay" in out
    bad = tmp_path / "bad.toml"
    doc = {**STUDY, "conditions": [{"name": "x", "scenario": "missing"}],
           "design": {"practice": "nope"}}  # fmt: skip
    bad.write_text(tomli_w.dumps(doc), encoding="utf-8")
    code, _, err = cli(capsys, ran, "validate", str(bad))
    assert code == 1
    assert "conditions[0].scenario:" in err and "design.practice:" in err
    code, _, err = cli(capsys, ran, "validate", str(tmp_path / "absent.toml"))
    assert code == 1 and "absent.toml: cannot read" in err


def test_hrn_study_enrol_prints_the_link(ran: Ran, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = cli(capsys, ran, "enrol", "pilot", "p99")
    assert code == 0
    (link,) = out.splitlines()
    assert link.startswith(ran.live.base + "/?session=") and "&token=" in link
    assert err.startswith("order: ")
    code, _, err = cli(capsys, ran, "enrol", "pilot", "p99")
    assert code == 1 and "HTTP 409" in err
    code, _, err = cli(capsys, ran, "enrol", "nothing", "p1")
    assert code == 1 and "HTTP 404" in err and "nothing" in err


def test_hrn_study_export_and_report(
    ran: Ran, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out_dir = tmp_path / "export"
    code, out, _ = cli(capsys, ran, "export", "pilot", "--out", str(out_dir))
    assert code == 0 and f"into {out_dir}" in out
    for name in ("trials.csv", "sessions.csv", "answers.csv", "datapackage.json", "study.toml"):
        assert (out_dir / name).is_file(), name
    code, out, _ = cli(
        capsys, ran, "report", "pilot", "--no-figures", "--out", str(tmp_path / "server.html")
    )
    assert code == 0 and "server.html" in out
    page = (tmp_path / "server.html").read_text(encoding="utf-8")
    assert "<img" not in page
    server = report_data(page)
    # The same numbers from the exported folder and from its zip, without the server.
    for source, more in ((out_dir, ["--no-figures"]), (out_dir / "dataset.zip", [])):
        target = tmp_path / f"{source.name}.html"
        assert main(["study", "report", str(source), "--out", str(target), *more]) == 0
        page = target.read_text(encoding="utf-8")
        assert ("<img" in page) == (not more)
        local = report_data(page)
        assert local["measures"] == server["measures"]
        assert local["orders"] == server["orders"]
    bad = tmp_path / "not-a-dataset.zip"
    bad.write_bytes(b"nope")
    assert main(["study", "report", str(bad)]) == 1
    assert "expected a dataset" in capsys.readouterr().err


def test_no_token_and_no_server_are_named(
    ran: Ran, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.delenv("HRN_TOKEN", raising=False)
    assert main(["study", "enrol", "pilot", "p5", "--server", ran.live.base]) == 1
    assert "--token T or HRN_TOKEN" in capsys.readouterr().err
    assert main(["study", "enrol", "pilot", "p5", "--server", "http://127.0.0.1:9",
                 "--token", TOKEN]) == 1  # fmt: skip
    assert "cannot reach the server" in capsys.readouterr().err


def test_a_deleted_study_is_read_from_its_sessions(ran: Ran) -> None:
    gone = {**STUDY, "name": "gone", "title": "Gone"}
    assert ran.live.http.post("/api/studies", json=gone).status_code == 201
    r = ran.live.http.post("/api/studies/gone/sessions", json={"participant": "p1"})
    assert r.status_code == 201
    assert ran.live.http.delete("/api/studies/gone").status_code == 204
    assert ran.live.http.get("/api/studies/gone").status_code == 404
    r = ran.live.http.get("/api/studies/gone/trials.csv")
    assert r.status_code == 200 and r.text.splitlines()[0].endswith(
        ",tlx_raw,sure,degraded,lateness_p99,overruns,stale_share"
    )
    assert 'filename="gone-trials.csv"' in r.headers["content-disposition"]
    r = ran.live.http.get("/api/studies/gone/report", params={"figures": "false"})
    assert r.status_code == 200 and report_data(r.text)["title"] == "Gone"
    z = zipfile.ZipFile(io.BytesIO(ran.live.http.get("/api/studies/gone/dataset.zip").content))
    assert 'title = "Gone"' in z.read("study.toml").decode()
    assert len(z.read("sessions.csv").decode().splitlines()) == 2


# -- in-process: hrn study against a fake REST server of the test's own ----------------------
# (fast: no hrn serve, no sessions walked; they check what the CLI sends and prints)


@dataclass
class Fake:
    base: str
    #: (method, path) -> (status, body); what the server answers.
    answers: dict[tuple[str, str], tuple[int, bytes]]
    #: every request: (method, path, headers, body)
    seen: list[tuple[str, str, dict[str, str], bytes]]


@pytest.fixture
def fake() -> Iterator[Fake]:
    import http.server
    import threading

    answers: dict[tuple[str, str], tuple[int, bytes]] = {}
    seen: list[tuple[str, str, dict[str, str], bytes]] = []

    class Handler(http.server.BaseHTTPRequestHandler):
        def answer(self) -> None:
            size = int(self.headers.get("Content-Length") or 0)
            body = self.rfile.read(size) if size else b""
            seen.append((self.command, self.path, dict(self.headers.items()), body))
            status, data = answers.get((self.command, self.path), (404, b'{"detail":"none"}'))
            self.send_response(status)
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        do_GET = do_POST = answer

        def log_message(self, *args: Any) -> None:
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=server.serve_forever, args=(0.02,), daemon=True)
    thread.start()
    try:
        yield Fake(f"http://127.0.0.1:{server.server_address[1]}", answers, seen)
    finally:
        server.shutdown()
        server.server_close()
        thread.join(10)


def study_cli(capsys: pytest.CaptureFixture[str], fake: Fake, *argv: str) -> tuple[int, str, str]:
    code = main(["study", *argv, "--server", fake.base + "/", "--token", "tok"])
    out, err = capsys.readouterr()
    return code, out, err


def study_toml(**over: Any) -> str:
    import tomli_w

    return tomli_w.dumps({**STUDY, **over})


def test_in_process_validate_prints_the_studys_shape(
    fake: Fake, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "s.toml"
    f.write_text(study_toml(), encoding="utf-8")
    fake.answers["POST", "/api/studies/validate"] = (200, b'{"valid": true, "problems": []}')
    code, out, err = study_cli(capsys, fake, "validate", str(f))
    assert (code, err) == (0, "")
    assert out.splitlines() == [
        f"{f}: ok",
        "  name        pilot",
        "  conditions  no-delay, delay",
        "  design      order latin-square, repetitions 1, practice no-delay",
        "  questionnaires 1",
    ]
    ((method, path, headers, body),) = fake.seen
    assert (method, path, body.decode()) == ("POST", "/api/studies/validate", f.read_text())
    assert headers["Authorization"] == "Bearer tok"
    assert headers["Content-Type"] == "application/toml"


def test_in_process_validate_defaults_and_an_inline_practice(
    fake: Fake, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "s.toml"
    f.write_text('name = "bare"\n[[conditions]]\nscenario = "fast"\n', encoding="utf-8")
    fake.answers["POST", "/api/studies/validate"] = (200, b'{"valid": true}')
    code, out, _ = study_cli(capsys, fake, "validate", str(f))
    assert code == 0
    assert out.splitlines()[2:] == [
        "  conditions  ?",
        "  design      order fixed, repetitions 1, practice none",
        "  questionnaires 0",
    ]
    design = {"order": "fixed", "repetitions": 2, "practice": {"name": "warm", "scenario": "fast"}}
    f.write_text(study_toml(design=design), encoding="utf-8")
    code, out, _ = study_cli(capsys, fake, "validate", str(f))
    assert (
        out.splitlines()[3]
        == "  design      order fixed, repetitions 2, practice warm (fast, inline)"
    )


def test_in_process_validate_names_every_problem(
    fake: Fake, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "s.toml"
    f.write_text(study_toml(), encoding="utf-8")
    problems = [{"field": "conditions[0].scenario", "message": "no scenario 'x'"},
                {"field": "design.practice", "message": "not a condition"}]  # fmt: skip
    fake.answers["POST", "/api/studies/validate"] = (
        200, json.dumps({"valid": False, "problems": problems}).encode())  # fmt: skip
    code, out, err = study_cli(capsys, fake, "validate", str(f))
    assert (code, out) == (1, "")
    assert err.splitlines() == [
        f"{f}: 2 problem(s)",
        "  conditions[0].scenario: no scenario 'x'",
        "  design.practice: not a condition",
    ]


def test_in_process_an_http_error_names_the_call_its_status_and_detail(
    fake: Fake, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "s.toml"
    f.write_text(study_toml(), encoding="utf-8")
    detail = {"detail": [{"field": "name", "message": "too long"}, {"field": "x", "message": "y"}]}
    fake.answers["POST", "/api/studies/validate"] = (422, json.dumps(detail).encode())
    code, out, err = study_cli(capsys, fake, "validate", str(f))
    assert (code, out) == (1, "")
    assert err == ("error: POST /api/studies/validate: HTTP 422: \n  name: too long\n  x: y\n")
    fake.answers["POST", "/api/studies/validate"] = (409, b'{"detail": "taken"}')
    assert study_cli(capsys, fake, "validate", str(f))[2] == (
        "error: POST /api/studies/validate: HTTP 409: taken\n"
    )
    fake.answers["POST", "/api/studies/validate"] = (500, b"not json \xff")
    assert study_cli(capsys, fake, "validate", str(f))[2] == (
        "error: POST /api/studies/validate: HTTP 500: not json \ufffd\n"
    )
    fake.answers["POST", "/api/studies/validate"] = (500, b"[1]")  # JSON, no detail
    assert study_cli(capsys, fake, "validate", str(f))[2] == (
        "error: POST /api/studies/validate: HTTP 500: [1]\n"
    )


def test_in_process_an_unreadable_file_is_named_before_any_call(
    fake: Fake, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, err = study_cli(capsys, fake, "validate", str(tmp_path / "absent.toml"))
    assert (code, out) == (1, "")
    assert err == f"error: {tmp_path / 'absent.toml'}: cannot read: No such file or directory\n"
    assert fake.seen == []


def test_in_process_enrol_posts_the_participant_and_prints_the_link(
    fake: Fake, capsys: pytest.CaptureFixture[str]
) -> None:
    answer = {"session_url": "http://x/?session=s1&token=t", "order": ["delay", "no-delay"]}
    fake.answers["POST", "/api/studies/a%2Fb%20c/sessions"] = (201, json.dumps(answer).encode())
    code, out, err = study_cli(capsys, fake, "enrol", "a/b c", "p 1")
    assert (code, out, err) == (0, "http://x/?session=s1&token=t\n", "order: delay no-delay\n")
    ((method, _, headers, body),) = fake.seen
    assert method == "POST" and json.loads(body) == {"participant": "p 1"}
    assert headers["Content-Type"] == "application/json"
    code, out, err = study_cli(capsys, fake, "enrol", "a/b c", "p 1", "--json")
    assert (code, err) == (0, "") and out == json.dumps(answer, indent=2) + "\n"


def test_in_process_the_server_and_token_come_from_the_environment(
    fake: Fake, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    answer = {"session_url": "link", "order": []}
    fake.answers["POST", "/api/studies/s/sessions"] = (201, json.dumps(answer).encode())
    monkeypatch.setenv("HRN_URL", fake.base)
    monkeypatch.setenv("HRN_TOKEN", "envtok")
    assert main(["study", "enrol", "s", "p"]) == 0
    assert capsys.readouterr().out == "link\n"
    assert fake.seen[-1][2]["Authorization"] == "Bearer envtok"
    monkeypatch.delenv("HRN_TOKEN")
    assert main(["study", "enrol", "s", "p"]) == 1
    assert capsys.readouterr().err == (
        f"error: {fake.base}: the experimenter token: --token T or HRN_TOKEN\n"
    )
    assert len(fake.seen) == 1  # nothing sent without a token
    monkeypatch.delenv("HRN_URL")
    assert main(["study", "enrol", "s", "p", "--token", "t"]) == 1
    assert capsys.readouterr().err.startswith("error: http://127.0.0.1:8000: ")


def dataset_zip(**extra: bytes) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("trials.csv", "a,b\n")
        z.writestr("study.toml", study_toml())
        z.writestr("t1/summary.json", "{}")
        z.writestr("t2/summary.json", "{}")
        z.writestr("t2/samples.csv", "x\n")
        for name, data in extra.items():
            z.writestr(name, data)
    return buf.getvalue()


def test_in_process_export_unpacks_the_dataset_and_keeps_the_zip(
    fake: Fake, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = dataset_zip()
    fake.answers["GET", "/api/studies/pilot/dataset.zip"] = (200, data)
    out_dir = tmp_path / "new" / "dir"
    code, out, _ = study_cli(capsys, fake, "export", "pilot", "--out", str(out_dir))
    assert code == 0
    assert out.splitlines() == [
        f"pilot: 2 trials with samples into {out_dir}",
        *[f"  wrote {out_dir / n}" for n in
          ("trials.csv", "sessions.csv", "answers.csv", "datapackage.json", "dataset.zip")],
    ]  # fmt: skip
    assert (out_dir / "dataset.zip").read_bytes() == data
    assert (out_dir / "t2" / "samples.csv").read_text() == "x\n"
    # again into the same folder: it exists already, and is written over
    assert study_cli(capsys, fake, "export", "pilot", "--out", str(out_dir))[0] == 0


@pytest.mark.parametrize("member", ["../evil.txt", "/abs.txt", "a/../../evil.txt"])
def test_in_process_export_refuses_an_entry_outside_the_folder(
    fake: Fake, tmp_path: Path, capsys: pytest.CaptureFixture[str], member: str
) -> None:
    fake.answers["GET", "/api/studies/pilot/dataset.zip"] = (200, dataset_zip(**{member: b"x"}))
    code, _, err = study_cli(capsys, fake, "export", "pilot", "--out", str(tmp_path / "o"))
    assert code == 1
    assert err == f"error: dataset.zip: refusing the entry {member!r} (outside DIR)\n"
    assert not (tmp_path / "evil.txt").exists() and not (tmp_path / "o" / "trials.csv").exists()


def test_in_process_report_of_a_name_asks_the_server(
    fake: Fake, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    fake.answers["GET", "/api/studies/pilot/report"] = (200, "<p>é</p>".encode())
    fake.answers["GET", "/api/studies/pilot/report?figures=false"] = (200, b"<p>no</p>")
    monkeypatch.chdir(tmp_path)
    code, out, _ = study_cli(capsys, fake, "report", "pilot")
    assert (code, out) == (0, "pilot: wrote pilot-report.html\n")
    assert (tmp_path / "pilot-report.html").read_text(encoding="utf-8") == "<p>é</p>"
    target = tmp_path / "deep" / "r.html"
    code, out, _ = study_cli(capsys, fake, "report", "pilot", "--no-figures", "--out", str(target))
    assert (code, out) == (0, f"pilot: wrote {target}\n")
    assert target.read_text() == "<p>no</p>"


def test_in_process_a_local_report_needs_a_dataset_with_a_study(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.zip"
    bad.write_bytes(b"nope")
    assert main(["study", "report", str(bad)]) == 1
    assert capsys.readouterr().err.startswith(
        f"error: {bad}: expected a dataset (dataset.zip or the folder of hrn study export, "
        "with trials.csv and study.toml): "
    )
    folder = tmp_path / "folder"
    folder.mkdir()
    (folder / "trials.csv").write_text("a\n")
    assert main(["study", "report", str(folder)]) == 1
    assert "expected a dataset" in capsys.readouterr().err
    (folder / "study.toml").write_text("name = [")
    assert main(["study", "report", str(folder)]) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"error: {folder}: study.toml is not a study as the server writes it: ")
    (folder / "study.toml").write_text('name = "x"\n')
    assert main(["study", "report", str(folder)]) == 1
    assert "is not a study as the server writes it" in capsys.readouterr().err
    nostudy = tmp_path / "n.zip"
    with zipfile.ZipFile(nostudy, "w") as z:
        z.writestr("trials.csv", "a\n")
    assert main(["study", "report", str(nostudy)]) == 1
    assert "expected a dataset" in capsys.readouterr().err


def test_in_process_a_local_report_of_a_folder_or_its_zip_is_the_servers_page(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from server import report
    from server.dataset import ID_COLUMNS, METRIC_COLUMNS
    from server.study import Study

    study = {**STUDY, "questionnaires": [{**STUDY["questionnaires"][0], "name": "after"}]}
    rows = [",".join((*ID_COLUMNS, *METRIC_COLUMNS))]
    for i, p in enumerate(("p1", "p2")):
        for pos, c in enumerate(("no-delay", "delay")):
            cells = [f"s{i}", p, c, pos + 1, 1, "false", f"t{i}{pos}", "finished", 1, "",
                     "true", 100, 1.0, 0.5 + i, 0.4, 0.01, 0.02, 0.3, 0.1, 2, 0.0, 0.0]  # fmt: skip
            rows.append(",".join(map(str, cells)))
    trials = "\n".join(rows) + "\n"
    folder = tmp_path / "export"
    folder.mkdir()
    (folder / "trials.csv").write_text(trials, encoding="utf-8")
    (folder / "study.toml").write_text(study_toml(**study), encoding="utf-8")
    with zipfile.ZipFile(folder / "dataset.zip", "w") as z:
        z.writestr("trials.csv", trials)
        z.writestr("study.toml", study_toml(**study))
    expected = report.of_study(trials, Study.model_validate(study), False)
    assert "<img" not in expected
    monkeypatch.chdir(tmp_path)
    for source in (folder, folder / "dataset.zip"):
        assert main(["study", "report", str(source), "--no-figures"]) == 0
        assert capsys.readouterr().out == "pilot: wrote pilot-report.html\n"
        assert (tmp_path / "pilot-report.html").read_text(encoding="utf-8") == expected
    # with its figures by default (the page of the same numbers, one figure per measure)
    assert main(["study", "report", str(folder / "dataset.zip")]) == 0
    page = (tmp_path / "pilot-report.html").read_text(encoding="utf-8")
    assert "<img" in page and report_data(page) == report_data(expected)


def study_help(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    with pytest.raises(SystemExit) as done:
        main(["study", *argv, "--help"])
    assert done.value.code == 0
    return " ".join(capsys.readouterr().out.split())


def test_in_process_help_describes_each_subcommand_and_option(
    capsys: pytest.CaptureFixture[str],
) -> None:
    out = study_help(capsys)
    assert "usage: hrn study [-h] {validate,enrol,export,report} ..." in out
    assert (
        "Studies on a running hrn serve: check a study file, enrol a participant (prints the "
        "session link), export the dataset, write the report."
    ) in out
    for line in (
        "validate check a study file (TOML) against the server",
        "enrol enrol a participant; print the session link",
        "export download the dataset and unpack it",
        "report write the report (HTML)",
    ):
        assert line in out
    server = (
        "--server URL the server (default HRN_URL, else http://127.0.0.1:8000) "
        "--token TOKEN the experimenter token (default HRN_TOKEN)"
    )
    assert "hrn study validate [-h] [--server URL] [--token TOKEN] FILE" in study_help(
        capsys, "validate"
    )
    out = study_help(capsys, "enrol")
    assert "hrn study enrol [-h] [--json] [--server URL] [--token TOKEN] NAME PARTICIPANT" in out
    assert "NAME the study's name PARTICIPANT the participant's label" in out
    assert "--json print the whole answer as JSON " + server in out
    out = study_help(capsys, "export")
    assert "hrn study export [-h] --out DIR [--server URL] [--token TOKEN] NAME" in out
    assert "--out DIR folder to write it into " + server in out
    out = study_help(capsys, "report")
    assert "[--out FILE] [--no-figures] [--server URL] [--token TOKEN] NAME_OR_ZIP" in out
    assert "NAME_OR_ZIP a study's name on the server, or a dataset: its dataset.zip or " \
        "export folder" in out  # fmt: skip
    assert (
        "--out FILE the page (default ./NAME-report.html) --no-figures numbers and tables only "
        "(faster to make) " + server
    ) in out


def test_in_process_a_subcommand_is_required(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as usage:
        main(["study"])
    assert usage.value.code == 2
    assert "the following arguments are required: study_command" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["study", "export", "x"])
    assert "the following arguments are required: --out" in capsys.readouterr().err
