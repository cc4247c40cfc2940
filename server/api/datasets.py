"""A study's data over REST: ``GET /api/studies/{name}/trials.csv``, ``/dataset.zip`` and
``/report`` (experimenter only), from :mod:`server.dataset` and :mod:`server.report`.

The study is the file the server offers under that name (its conditions, items and design
as they are now); when the file is gone (deleted) but sessions of it are stored, the study as
the last of them was enrolled in. Neither: 404. Each answer is built when asked for, from
the database as it is then, in a worker thread (FastAPI runs these handlers off the event
loop), so running trials keep their ticks.
"""

from __future__ import annotations

import tempfile
from collections.abc import Iterator
from typing import IO

from fastapi import APIRouter, Response
from fastapi.responses import StreamingResponse

from server import dataset, report
from server.api.auth import Experimenter
from server.api.deps import Server, ServerDep
from server.errors import NotFound
from server.scenario import ScenarioError
from server.study import Study

router = APIRouter(prefix="/api/studies", tags=["datasets"], dependencies=[Experimenter])

#: The report's own Content-Security-Policy: its inline style and data: images, nothing else.
REPORT_CSP = "default-src 'none'; img-src data:; style-src 'unsafe-inline'; frame-ancestors 'none'"
#: Bytes read from the zip's temporary file per chunk sent.
CHUNK = 1 << 16


def study_of(server: Server, name: str) -> Study:
    """The study named ``name``: its file, else the version its last session holds."""
    if server.studies.find(name) is not None:
        try:
            return server.studies.load(name)
        except (ScenarioError, NotFound, KeyError):
            pass  # a scenario it names is gone: the sessions' copy still describes the data
    conn = server.recorder.reader()
    try:
        docs = dataset.study_docs(conn, name)
    finally:
        conn.close()
    if not docs:
        names = ", ".join(e.name for e in server.studies.entries()) or "none"
        raise NotFound(f"no study named {name!r} and no session of one; studies: {names}")
    return Study.model_validate(docs[-1])


def _trials_csv(server: Server, study: Study) -> str:
    conn = server.recorder.reader()
    try:
        return dataset.trials_table(conn, study.name, [study.model_dump(mode="json")]).csv()
    finally:
        conn.close()


@router.get(
    "/{name}/trials.csv",
    summary="A study's trials, one row each",
    response_class=Response,
    responses={
        200: {"content": {"text/csv": {}}, "description": "one row per trial"},
        404: {"description": "no such study"},
    },
)
def trials_csv(name: str, server: ServerDep) -> Response:
    """One row per trial of the study's sessions, practice and repeats included: which
    trial (session, participant, condition, position, repetition, practice, trial, state,
    attempt, repeat_of, scripted), every measure of its summary.json, its NASA-TLX scores and
    the study's own items (docs/studies.md has every column with its unit)."""
    study = study_of(server, name)
    return Response(
        _trials_csv(server, study),
        media_type="text/csv",
        headers={"Content-Disposition": f'attachment; filename="{name}-trials.csv"'},
    )


@router.get(
    "/{name}/dataset.zip",
    summary="A study's whole dataset",
    response_class=Response,
    responses={
        200: {"content": {"application/zip": {}}, "description": "the dataset"},
        404: {"description": "no such study"},
    },
)
def dataset_zip(name: str, server: ServerDep) -> StreamingResponse:
    """``trials.csv``, ``sessions.csv``, ``answers.csv``, every trial's ``samples.csv`` and
    ``summary.json`` (``trials/ID/``), the study file (``study.toml``) and a
    ``datapackage.json`` describing every column with its unit (Frictionless Data)."""
    study = study_of(server, name)
    f = tempfile.TemporaryFile()  # noqa: SIM115 - closed by the response's generator
    try:
        conn = server.recorder.reader()
        try:
            dataset.write_zip(f, conn, study.model_dump(mode="json"), study.to_toml())
        finally:
            conn.close()
        f.seek(0)
    except BaseException:
        f.close()
        raise
    return StreamingResponse(
        _chunks(f),
        media_type="application/zip",
        headers={"Content-Disposition": f'attachment; filename="{name}-dataset.zip"'},
    )


def _chunks(f: IO[bytes]) -> Iterator[bytes]:
    try:
        while data := f.read(CHUNK):
            yield data
    finally:
        f.close()


@router.get(
    "/{name}/report",
    summary="A study's report",
    response_class=Response,
    responses={
        200: {"content": {"text/html": {}}, "description": "a self-contained HTML page"},
        404: {"description": "no such study"},
    },
)
def study_report(name: str, server: ServerDep, figures: bool = True) -> Response:
    """The conditions compared across participants, as one HTML page that needs nothing
    else: per measure and condition n, mean with 95% interval, median; paired differences
    with a Wilcoxon test from 6 pairs; per-participant lines, box plots, order effects; what
    the data cannot support. The numbers are also in the page as JSON
    (``<script type="application/json" id="report-data">``). ``figures=false``: the numbers
    and tables only, made in a fraction of the time."""
    study = study_of(server, name)
    page = report.of_study(_trials_csv(server, study), study, figures)
    return Response(
        page,
        media_type="text/html",
        headers={
            "Content-Security-Policy": REPORT_CSP,
            "Content-Disposition": f'inline; filename="{name}-report.html"',
        },
    )
