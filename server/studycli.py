"""``hrn study validate FILE | enrol NAME PARTICIPANT | export NAME --out DIR | report
NAME_OR_ZIP [--out FILE]``: studies on a running server (``hrn serve``), from the command
line.

Every subcommand but a local ``report`` talks to the server's REST API with the
experimenter token: ``--server URL`` (default ``HRN_URL``, else http://127.0.0.1:8000) and
``--token T`` (default ``HRN_TOKEN``), as ``hrn plot`` does. Errors are one line each on
stderr (a 422's every problem, ``field: message``), exit code 1.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
import tomllib
import urllib.error
import urllib.parse
import urllib.request
import zipfile
from dataclasses import dataclass
from pathlib import Path

from pydantic import ValidationError

from server import report
from server.study import Study

#: Where the server is when neither --server nor HRN_URL says.
DEFAULT_SERVER = "http://127.0.0.1:8000"
#: Seconds to wait for one answer of the server (an export of a big study takes a while).
TIMEOUT = 300.0


class StudyCliError(Exception):
    """What went wrong, as one line (or a few: every problem of a study file)."""


@dataclass(frozen=True)
class Api:
    """A running server's REST API, with the experimenter token."""

    base: str
    token: str | None

    @classmethod
    def of(cls, args: argparse.Namespace) -> Api:
        base = args.server or os.environ.get("HRN_URL") or DEFAULT_SERVER
        return cls(base.rstrip("/"), args.token or os.environ.get("HRN_TOKEN"))

    def call(
        self, method: str, path: str, body: bytes | None = None, kind: str = "application/json"
    ) -> bytes:
        """The answer's body; StudyCliError naming the status and the server's detail."""
        if not self.token:
            raise StudyCliError(f"{self.base}: the experimenter token: --token T or HRN_TOKEN")
        headers = {"Authorization": f"Bearer {self.token}"}
        if body is not None:
            headers["Content-Type"] = kind
        req = urllib.request.Request(self.base + path, data=body, method=method, headers=headers)
        try:
            with urllib.request.urlopen(req, timeout=TIMEOUT) as resp:
                data: bytes = resp.read()
                return data
        except urllib.error.HTTPError as exc:
            raise StudyCliError(
                f"{method} {path}: HTTP {exc.code}: {_detail(exc.read())}"
            ) from None
        except urllib.error.URLError as exc:
            raise StudyCliError(f"{self.base}: cannot reach the server: {exc.reason}") from None


def _detail(body: bytes) -> str:
    """An error body's ``detail``: a sentence, or a 422's problems one a line."""
    text = body.decode("utf-8", "replace")
    with contextlib.suppress(json.JSONDecodeError, AttributeError):
        detail = json.loads(text).get("detail", text)
        if isinstance(detail, list):
            return "\n" + "\n".join(f"  {p.get('field')}: {p.get('message')}" for p in detail)
        return str(detail)
    return text


def _quote(name: str) -> str:
    return urllib.parse.quote(name, safe="")


# -- the subcommands -------------------------------------------------------------------------


def cmd_validate(args: argparse.Namespace) -> int:
    """Check a study file against the server's scenarios; print its shape or its problems."""
    path = Path(args.file)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise StudyCliError(f"{path}: cannot read: {exc.strerror}") from None
    answer = json.loads(
        Api.of(args).call("POST", "/api/studies/validate", text.encode(), "application/toml")
    )
    if not answer.get("valid"):
        print(f"{path}: {len(answer['problems'])} problem(s)", file=sys.stderr)
        for p in answer["problems"]:
            print(f"  {p['field']}: {p['message']}", file=sys.stderr)
        return 1
    doc = tomllib.loads(text)
    print(f"{path}: ok")
    print(f"  name        {doc.get('name')}")
    print(f"  conditions  {', '.join(c.get('name', '?') for c in doc.get('conditions', []))}")
    design = doc.get("design", {})
    practice = design.get("practice")
    if isinstance(practice, dict):
        practice = f"{practice.get('name')} ({practice.get('scenario')}, inline)"
    print(
        f"  design      order {design.get('order', 'fixed')}, "
        f"repetitions {design.get('repetitions', 1)}, practice {practice or 'none'}"
    )
    print(f"  questionnaires {len(doc.get('questionnaires', []))}")
    return 0


def cmd_enrol(args: argparse.Namespace) -> int:
    """Enrol a participant; print the session link (with --json, the whole answer)."""
    body = json.dumps({"participant": args.participant}).encode()
    answer = json.loads(
        Api.of(args).call("POST", f"/api/studies/{_quote(args.name)}/sessions", body)
    )
    if args.json:
        print(json.dumps(answer, indent=2))
    else:
        print(answer["session_url"])
        print(f"order: {' '.join(answer['order'])}", file=sys.stderr)
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    """Download a study's dataset.zip and unpack it into --out."""
    data = Api.of(args).call("GET", f"/api/studies/{_quote(args.name)}/dataset.zip")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        for member in z.namelist():
            if member.startswith("/") or ".." in Path(member).parts:
                raise StudyCliError(f"dataset.zip: refusing the entry {member!r} (outside DIR)")
        z.extractall(out)
        trials = sum(1 for m in z.namelist() if m.endswith("/summary.json"))
    (out / "dataset.zip").write_bytes(data)
    print(f"{args.name}: {trials} trials with samples into {out}")
    for name in ("trials.csv", "sessions.csv", "answers.csv", "datapackage.json", "dataset.zip"):
        print(f"  wrote {out / name}")
    return 0


def local_report(path: Path, figures: bool = True) -> tuple[str, str]:
    """(name, page) of an exported dataset: its zip, or the folder ``export`` wrote."""
    try:
        if path.is_dir():
            trials = (path / "trials.csv").read_text(encoding="utf-8")
            toml = (path / "study.toml").read_text(encoding="utf-8")
        else:
            with zipfile.ZipFile(path) as z:
                trials = z.read("trials.csv").decode("utf-8")
                toml = z.read("study.toml").decode("utf-8")
    except (OSError, KeyError, zipfile.BadZipFile) as exc:
        raise StudyCliError(
            f"{path}: expected a dataset (dataset.zip or the folder of hrn study export, with "
            f"trials.csv and study.toml): {exc}"
        ) from None
    try:
        study = Study.model_validate(tomllib.loads(toml))
    except (tomllib.TOMLDecodeError, ValidationError) as exc:
        raise StudyCliError(
            f"{path}: study.toml is not a study as the server writes it: {exc}"
        ) from None
    return study.name, report.of_study(trials, study, figures)


def cmd_report(args: argparse.Namespace) -> int:
    """Write a study's report: from a dataset (zip or folder) here, or a name's from the
    server."""
    path = Path(args.study)
    if path.exists():
        name, page = local_report(path, not args.no_figures)
    else:
        name = args.study
        query = "?figures=false" if args.no_figures else ""
        data = Api.of(args).call("GET", f"/api/studies/{_quote(name)}/report{query}")
        page = data.decode("utf-8")
    out = Path(args.out) if args.out else Path(f"{name}-report.html")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(page, encoding="utf-8")
    print(f"{name}: wrote {out}")
    return 0


def run(args: argparse.Namespace) -> int:
    """Run a subcommand; its errors as lines on stderr and exit code 1."""
    try:
        code: int = args.study_func(args)
    except StudyCliError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return code


def add_command(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``hrn study`` on the CLI's subparsers."""
    p = subparsers.add_parser(
        "study",
        help="studies on a running server: validate, enrol, export, report",
        description="Studies on a running hrn serve: check a study file, enrol a "
        "participant (prints the session link), export the dataset, write the report.",
    )
    sub = p.add_subparsers(dest="study_command", required=True)

    def server_args(q: argparse.ArgumentParser) -> None:
        q.add_argument(
            "--server",
            metavar="URL",
            help=f"the server (default HRN_URL, else {DEFAULT_SERVER})",
        )
        q.add_argument("--token", help="the experimenter token (default HRN_TOKEN)")
        q.set_defaults(func=run)

    q = sub.add_parser("validate", help="check a study file (TOML) against the server")
    q.add_argument("file", metavar="FILE")
    server_args(q)
    q.set_defaults(study_func=cmd_validate)

    q = sub.add_parser("enrol", help="enrol a participant; print the session link")
    q.add_argument("name", metavar="NAME", help="the study's name")
    q.add_argument("participant", metavar="PARTICIPANT", help="the participant's label")
    q.add_argument("--json", action="store_true", help="print the whole answer as JSON")
    server_args(q)
    q.set_defaults(study_func=cmd_enrol)

    q = sub.add_parser("export", help="download the dataset and unpack it")
    q.add_argument("name", metavar="NAME", help="the study's name")
    q.add_argument("--out", required=True, metavar="DIR", help="folder to write it into")
    server_args(q)
    q.set_defaults(study_func=cmd_export)

    q = sub.add_parser("report", help="write the report (HTML)")
    q.add_argument(
        "study",
        metavar="NAME_OR_ZIP",
        help="a study's name on the server, or a dataset: its dataset.zip or export folder",
    )
    q.add_argument("--out", metavar="FILE", help="the page (default ./NAME-report.html)")
    q.add_argument(
        "--no-figures", action="store_true", help="numbers and tables only (faster to make)"
    )
    server_args(q)
    q.set_defaults(study_func=cmd_report)
