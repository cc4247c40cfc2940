"""``hrn sweep`` as a user runs it, killed mid-run and resumed (server/sweepcli.py)."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from server import batchkernel, engines
from server.cli import main
from server.sweep import Progress, load_sweep
from server.sweepcli import _bar, summary_line

ROOT = Path(__file__).resolve().parents[1]

SWEEP = """\
scenario = "paper-delay"
operator = "proportional:gain=0.5,vmax=0.2"
[fixed]
"sim.plant" = "kinematic"
"sim.duration" = {duration}
[grid]
"channel.kind" = ["delayed", "scattering"]
"graph.a" = {a}
"""


def write(tmp_path: Path, a: str = "[0.2, 2.0]", duration: float = 5) -> Path:
    path = tmp_path / "s.toml"
    path.write_text(SWEEP.format(a=a, duration=duration), encoding="utf-8")
    return path


def test_in_process_sweep_prints_a_last_line_and_writes_its_files(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write(tmp_path)
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out), "--workers", "1", "--quiet"]) == 0
    meta = json.loads((out / "sweep.json").read_text(encoding="utf-8"))
    falls = sum(meta["fallbacks"].values())
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last.startswith(f"4 runs: 4 computed, 0 cached, {falls} single-run fallbacks")
    assert last.endswith(f"results in {out / 'results.csv'}")
    assert (out / "results.csv").read_text(encoding="utf-8").count("\n") == 5
    assert main(["sweep", str(path), "--out", str(out), "--workers", "1", "--quiet"]) == 0
    assert "4 runs: 0 computed, 4 cached" in capsys.readouterr().out
    assert not (out / "runs").exists()
    assert main(["sweep", str(path), "--out", str(out), "--workers", "1", "--keep-samples"]) == 0
    assert sorted(p.name for p in (out / "runs").iterdir()) == ["00000", "00001", "00002", "00003"]


def test_in_process_bad_options_and_files_are_errors_naming_them(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write(tmp_path)
    out = str(tmp_path / "out")
    assert main(["sweep", str(path), "--out", out, "--workers", "0"]) == 2
    assert "--workers must be at least 1 (got 0)" in capsys.readouterr().err
    assert main(["sweep", str(path), "--out", out, "--scheduler", "tcp://127.0.0.1:1"]) == 2
    assert capsys.readouterr().err == "error: --scheduler needs --engine dask\n"
    bad = write(tmp_path, a="[]")
    assert main(["sweep", str(bad), "--out", out]) == 1
    err = capsys.readouterr().err
    assert "grid.graph.a" in err and "a non-empty list" in err and "(got [])" in err
    assert not (tmp_path / "out").exists()
    with pytest.raises(SystemExit) as usage:
        main(["sweep", str(path), "--engine", "slurm", "--out", out])
    assert usage.value.code == 2


def test_in_process_the_kernel_is_the_options_else_the_environments(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    args = ["sweep", str(write(tmp_path, a="[0.2]")), "--workers", "1", "--quiet"]
    monkeypatch.setenv("HRN_BATCH_KERNEL", "cuda")
    assert main([*args, "--out", str(tmp_path / "bad")]) == 1
    assert "error: HRN_BATCH_KERNEL: expected one of numpy, numba, got 'cuda'" in (
        capsys.readouterr().err
    )
    assert not (tmp_path / "bad").exists()
    assert main([*args, "--out", str(tmp_path / "out"), "--kernel", "numpy"]) == 0
    meta = json.loads((tmp_path / "out" / "sweep.json").read_text(encoding="utf-8"))
    assert meta["kernel"] == "numpy"
    with pytest.raises(SystemExit) as usage:
        main([*args, "--out", str(tmp_path / "out"), "--kernel", "fortran"])
    assert usage.value.code == 2

    def missing() -> None:
        raise batchkernel.KernelUnavailable("kernel = 'numba' needs numba: pip install it")

    monkeypatch.setattr(batchkernel, "loops", missing)
    assert main([*args, "--out", str(tmp_path / "none"), "--kernel", "numba"]) == 1
    assert "error: kernel = 'numba' needs numba" in capsys.readouterr().err
    assert not (tmp_path / "none").exists()


def test_in_process_a_scheduler_that_does_not_answer_is_an_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        address = f"tcp://127.0.0.1:{sock.getsockname()[1]}"
    monkeypatch.setattr(engines, "CONNECT_TIMEOUT", 0.5)
    args = ["sweep", str(write(tmp_path)), "--out", str(tmp_path / "out"), "--quiet"]
    assert main([*args, "--engine", "dask", "--scheduler", address]) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"error: --scheduler {address!r}: no Dask scheduler answered")


def test_the_progress_bar_shows_runs_rate_and_time_left(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    with _bar(True) as update:
        assert update is not None
        update(Progress(done=3, total=12, cached=1, elapsed=2.0, rate=1.0))
    text = err.getvalue()
    assert "3/12" in text and "1.0 runs/s" in text and "9 s left" in text
    with _bar(False) as none:
        assert none is None


def test_the_last_line_names_each_fallbacks_reason_with_its_count() -> None:
    meta = {"runs": 9, "computed": 5, "cached": 4, "fallbacks": {"pymunk": 2, "cap": 1}}
    assert summary_line(meta, Path("o")) == (
        "9 runs: 5 computed, 4 cached, 3 single-run fallbacks (2 pymunk; 1 cap); "
        f"results in {Path('o') / 'results.csv'}"
    )
    meta["fallbacks"] = {}
    assert summary_line(meta, Path("o")) == (
        "9 runs: 5 computed, 4 cached, 0 single-run fallbacks; "
        f"results in {Path('o') / 'results.csv'}"
    )


def test_a_bar_not_told_of_any_run_shows_no_time_left(monkeypatch: pytest.MonkeyPatch) -> None:
    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    with _bar(True) as update:
        assert update is not None
    assert "sweep" in err.getvalue() and "0.0 runs/s, ? left" in err.getvalue()
    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    with _bar(True) as update:
        assert update is not None
        update(Progress(done=0, total=5, cached=0, elapsed=1.0, rate=0.0))
    assert "0/5" in err.getvalue() and "0.0 runs/s, ? left" in err.getvalue()


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_terminal_gets_the_bar_and_quiet_or_a_pipe_does_not(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    path = write(tmp_path, a="[0.2]", duration=1)
    for quiet, tty, shown in ((False, True, True), (True, True, False), (False, False, False)):
        err = Terminal() if tty else io.StringIO()
        monkeypatch.setattr(sys, "stderr", err)
        out = tmp_path / f"out-{quiet}-{tty}"
        args = ["sweep", str(path), "--out", str(out), "--workers", "1"]
        assert main(args + ["--quiet"] * quiet) == 0
        assert ("runs/s" in err.getvalue()) is shown, (quiet, tty)
        assert ("2/2" in err.getvalue() and " 0 s left" in err.getvalue()) is shown  # told
        meta = json.loads((out / "sweep.json").read_text(encoding="utf-8"))
        assert (meta["workers"], meta["engine"]) == (1, "local")
    capsys.readouterr()


def test_hrn_sweep_and_every_option_of_it_say_what_they_are(
    capsys: pytest.CaptureFixture[str],
) -> None:
    import argparse

    from server.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert {c.dest: c.help for c in sub._choices_actions}["sweep"]
    sweep = sub.choices["sweep"]
    assert sweep.description and "DIR/results.csv" in sweep.description
    for action in sweep._actions:
        assert action.help, action.dest
    said = {(a.option_strings or [a.dest])[0]: a for a in sweep._actions}
    assert (said["--workers"].metavar, said["--scheduler"].metavar) == ("N", "ADDRESS")
    assert said["--out"].required and said["--quiet"].default is False
    with pytest.raises(SystemExit):
        main(["sweep", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "--workers N worker processes (default: every core)" in out


def cached(out: Path) -> int:
    return len(list((out / "cache").glob("*.json"))) if (out / "cache").is_dir() else 0


@pytest.mark.timeout(240)
def test_a_killed_sweep_resumes_computing_only_what_is_missing(tmp_path: Path) -> None:
    # 130 runs of 10 s in batches of 64 or more (one worker): killed as soon as the first
    # run is in the cache, while the second batch is running
    a = [round(0.1 + 0.05 * i, 2) for i in range(65)]
    path = write(tmp_path, a=str(a), duration=10)
    out = tmp_path / "out"
    runs = load_sweep(path).runs()
    total = len(runs)
    cut = engines.batches([(r.hash, {}) for r in runs])
    assert len(cut) >= 2  # [64, 64, 2] on two cores
    args = [sys.executable, "-m", "server", "sweep", str(path), "--out", str(out)]
    proc = subprocess.Popen(
        [*args, "--workers", "1", "--quiet"],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,  # its own group: the kill reaches any worker it started
    )
    try:
        deadline = time.monotonic() + 180
        while cached(out) == 0 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.005)
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
        assert proc.stderr is not None
        err = proc.stderr.read().decode()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL, err
    assert not (out / "results.csv").exists()
    kept = cached(out)
    assert 0 < kept < total
    before = {p.name: p.read_bytes() for p in (out / "cache").glob("*.json")}.items()
    again = subprocess.run(
        [*args, "--workers", "1", "--quiet"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=180,
        check=False,
    )
    assert again.returncode == 0, again.stderr
    meta = json.loads((out / "sweep.json").read_text(encoding="utf-8"))
    assert (meta["runs"], meta["computed"], meta["cached"]) == (total, total - kept, kept)
    assert f"{total - kept} computed, {kept} cached" in again.stdout
    assert cached(out) == total
    # the runs cached before the kill were not touched, and a run's numbers are its own
    # whatever batch it ran in: the resumed sweep is the uninterrupted one, byte for byte
    assert {p.name: p.read_bytes() for p in (out / "cache").glob("*.json")}.items() >= before
    fresh = tmp_path / "fresh"
    assert main(["sweep", str(path), "--out", str(fresh), "--workers", "1", "--quiet"]) == 0
    assert (out / "results.csv").read_bytes() == (fresh / "results.csv").read_bytes()
