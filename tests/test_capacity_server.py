"""Going over capacity on a real ``hrn serve`` subprocess (127.0.0.1) started with
``--max-trials 2``: two trials run, the third start is 503 with the number running and the
limit, and the two running trials go on, finish and keep every sample."""

from __future__ import annotations

from pathlib import Path

from tests.servers import process_server

#: Each trial runs 3 s of trial time at dt = 10 ms: 300 samples.
DURATION = 3.0
TICKS = 300


def test_a_start_beyond_max_trials_is_503_and_the_running_trials_are_unharmed(
    tmp_path: Path,
) -> None:
    with process_server(tmp_path, args=["--max-trials", "2"]) as (live, _):
        body = {"operator": "proportional", "overrides": {"sim.duration": DURATION}}
        a, b, c = (live.create(**body)["id"] for _ in range(3))
        live.act(a, "start")
        live.act(b, "start")
        r = live.http.post(f"/api/trials/{c}/start")
        assert r.status_code == 503, r.text
        refused = r.json()
        assert (refused["running"], refused["limit"], refused["source"]) == (2, 2, "--max-trials")
        assert refused["detail"].startswith(
            f"cannot start trial {c}: the server is at capacity: 2 trials running or paused, "
            "the limit is 2 (--max-trials)"
        )
        load = live.http.get("/api/load").json()
        assert (load["running"], load["limit"], load["level"]) == (2, 2, "full")
        assert live.trial(c)["state"] == "created"
        for t in (a, b):
            view = live.wait_state(t, "finished", timeout=60)
            assert view["ticks"] == TICKS
            rows = live.http.get(f"/api/trials/{t}/samples.csv").text.strip().splitlines()
            assert len(rows) == 1 + TICKS  # the header and every tick
            kinds = [e["kind"] for e in live.events(t)]
            assert kinds[0] == "created" and kinds[-1] == "finish", kinds
        # The places are free again: the third starts and runs to its end as well.
        assert live.act(c, "start")["state"] == "running"
        assert live.wait_state(c, "finished", timeout=60)["ticks"] == TICKS
