"""The link keys' checks (server/linkchecks.py and the model's fields): every rule, with the
dotted key, the value and the message checked; the defaults leave today's scenarios alone."""

from __future__ import annotations

from typing import Any

import pytest

from server import linkchecks, scenario
from server.limits import MAX_DELAY_SLOTS
from server.params import MAX_LIVE_DELAY_SLOTS
from server.problems import Problem
from server.scenario import Scenario, ScenarioError

SIX = [0.0] * 6


def problems(channel: dict[str, Any] | None = None, **tables: Any) -> dict[str, Problem]:
    """The problems of a scenario with these tables, by field (at least one expected)."""
    data: dict[str, Any] = {"sim": {"plant": "kinematic"}, **tables}
    if channel is not None:
        data["channel"] = channel
    with pytest.raises(ScenarioError) as exc:
        Scenario.parse(data)
    return {p.field: p for p in exc.value.problems}


def valid(channel: dict[str, Any] | None = None, **tables: Any) -> Scenario:
    data: dict[str, Any] = {"sim": {"plant": "kinematic"}, **tables}
    if channel is not None:
        data["channel"] = channel
    return Scenario.parse(data)


# -- today's scenarios ---------------------------------------------------------------------


def test_the_defaults_are_todays_channel_and_display() -> None:
    c, d = Scenario().channel, Scenario().display
    assert (c.delay_model, c.jitter, c.loss, c.loss_burst, c.send_every) == (
        "constant",
        0.0,
        0.0,
        1.0,
        1,
    )
    assert (c.policy, c.scaling, c.tdpa, c.delay_period) == ("zero", False, False, 1.0)
    assert (c.delay_min, c.delay_max, c.delay_walk, c.delay_steps, c.trace) == (None,) * 5
    assert (d.delay, d.jitter, d.loss, d.command_delay, d.command_jitter, d.command_loss) == (
        (0.0,) * 6
    )


def test_link_keys_at_their_defaults_are_left_out_of_files_and_json() -> None:
    s = Scenario()
    dumped = s.model_dump(mode="json")
    for key in scenario.CHANNEL_LINK_KEYS:
        assert key not in dumped["channel"], key
    for key in ("jitter", "loss", "command_delay", "command_jitter", "command_loss"):
        assert key not in dumped["display"], key
    assert "delay" not in dumped["display"]
    assert "delay_model" not in s.to_toml() and "jitter" not in s.to_toml()
    # A Python dump keeps them all (server/params.py rebuilds scenarios from one).
    assert s.model_dump()["channel"]["loss"] == 0.0
    assert s.model_dump()["display"]["command_loss"] == 0.0


def test_link_keys_that_are_set_are_written_and_read_back() -> None:
    s = valid(
        {
            "delay_model": "random-walk",
            "delay_min": 0.1,
            "delay_max": 0.9,
            "loss": [0.1, 0.0, 0.0, 0.0, 0.0, 0.2],
            "loss_burst": 2.0,
            "send_every": 2,
            "policy": "passive-hold",
            "scaling": True,
            "tdpa": True,
            "trace": [[0.0, "1-2", 0.5]],
            "delay_steps": [[0.0, 0.3]],
        },
        display={"delay": 0.1, "command_loss": 0.25},
    )
    dumped = s.model_dump(mode="json")
    assert dumped["channel"]["loss"] == [0.1, 0.0, 0.0, 0.0, 0.0, 0.2]
    assert dumped["channel"]["trace"] == [[0.0, "1-2", 0.5]]
    assert dumped["display"] == {**dumped["display"], "delay": 0.1, "command_loss": 0.25}
    assert "jitter" not in dumped["channel"]
    again = scenario.loads(s.resolved().to_toml())
    assert again == s.resolved()


# -- field checks --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("loss", 1.0, "must be < 1"),
        ("loss", -0.1, "must be >= 0"),
        ("loss_burst", 0.5, "must be >= 1"),
        ("jitter", -0.01, "must be >= 0"),
        ("send_every", 0, "must be >= 1"),
        ("send_every", 1.5, "Input should be a valid integer"),
        ("delay_period", 0.0, "must be > 0"),
        ("delay_min", -1.0, "must be >= 0"),
        ("delay_model", "gamma", "must be one of 'constant', 'uniform', 'steps'"),
        ("policy", "drop", "must be one of 'hold', 'zero' or 'passive-hold'"),
        ("send_every", 10**9, "(the limit MAX_TICKS)"),
    ],
)
def test_each_field_names_its_key_and_value(key: str, value: Any, message: str) -> None:
    got = problems({key: value})
    assert list(got) == [f"channel.{key}"]
    assert message in got[f"channel.{key}"].message
    assert got[f"channel.{key}"].value == value


def test_display_links_are_checked_as_fields() -> None:
    got = problems(display={"loss": 1.0, "command_jitter": -1.0, "command_loss": 2.0})
    assert set(got) == {"display.loss", "display.command_jitter", "display.command_loss"}
    assert got["display.loss"].message == "must be < 1.0"


def test_bad_rows_are_named_by_their_index() -> None:
    assert problems({"delay_steps": [[0.0, 0.1], [1.0, -0.1]]}) == {
        "channel.delay_steps[1][1]": Problem("channel.delay_steps[1][1]", -0.1, "must be >= 0.0")
    }
    got = problems({"delay_steps": [[[0.0, 0.1]], [[0.0, -1.0]]]})
    assert list(got) == ["channel.delay_steps[1][0][1]"]
    got = problems({"trace": [[0.0, "1-2", -0.5]]})
    assert list(got) == ["channel.trace[0][2]"]
    got = problems({"trace": [[0.0, 0.1, 0.2, 0.3]]})
    assert list(got) == ["channel.trace[0]"]
    assert "at most 2 items" in got["channel.trace[0]"].message


# -- per-edge lists ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("delay_model", ["constant"] * 5),
        ("delay_min", [0.1] * 7),
        ("delay_max", [0.1] * 5),
        ("delay_walk", [0.1] * 5),
        ("delay_period", [1.0] * 5),
        ("jitter", [0.0] * 5),
        ("loss", [0.0] * 5),
        ("loss_burst", [1.0] * 5),
        ("send_every", [1] * 5),
        ("policy", ["zero"] * 5),
        ("scaling", [False] * 5),
        ("tdpa", [False] * 5),
    ],
)
def test_a_per_edge_list_has_one_value_per_edge(key: str, value: list[Any]) -> None:
    got = problems({key: value})
    assert got == {
        f"channel.{key}": Problem(
            f"channel.{key}", value, "one value per edge: expected 6 values, or a single value"
        )
    }


def test_per_edge_steps_have_one_list_per_edge() -> None:
    got = problems({"delay_model": "steps", "delay_steps": [[[0.0, 0.1]]] * 5})
    assert got["channel.delay_steps"].message == (
        "rows [t, T] for every edge, or one list of rows per edge: expected 6 lists"
    )
    assert got["channel.delay_steps"].value == "5 lists of rows"


# -- what each kind accepts ----------------------------------------------------------------


@pytest.mark.parametrize(
    ("key", "value", "off"),
    [
        ("delay_model", "uniform", "'constant'"),
        ("jitter", 0.01, "0.0"),
        ("loss", [0.0, 0.0, 0.0, 0.0, 0.0, 0.1], "0.0"),
        ("send_every", 2, "1"),
        ("scaling", True, "False"),
        ("tdpa", True, "False"),
    ],
)
def test_direct_refuses_every_key_that_makes_a_link(key: str, value: Any, off: str) -> None:
    extra = {"delay_min": 0.1, "delay_max": 0.2} if key == "delay_model" else {}
    got = problems({"kind": "direct", "delay": 0.0, key: value, **extra})
    assert got == {
        f"channel.{key}": Problem(
            f"channel.{key}",
            value,
            f"kind 'direct' has no link: {key} must be {off} (its default); use kind "
            "'scattering' or 'delayed' for a link",
        )
    }


def test_direct_takes_a_policy_and_bounds_it_does_not_use() -> None:
    s = valid({"kind": "direct", "delay": 0.0, "policy": "hold", "delay_max": 3.0})
    assert s.channel.policy == "hold"


@pytest.mark.parametrize(
    ("key", "value", "shown"),
    [
        ("policy", "passive-hold", '"passive-hold"'),
        ("scaling", True, "true"),
        ("tdpa", True, "true"),
    ],
)
def test_delayed_refuses_what_acts_on_wave_energy(key: str, value: Any, shown: str) -> None:
    got = problems({"kind": "delayed", key: value})
    assert got == {
        f"channel.{key}": Problem(
            f"channel.{key}",
            value,
            f"{key} = {shown} needs kind 'scattering': it acts on the waves' energy, and "
            "kind 'delayed' sends states (a missing one is held)",
        )
    }
    per_edge = ["zero"] * 5 + ["passive-hold"] if key == "policy" else [False] * 5 + [True]
    assert f"channel.{key}" in problems({"kind": "delayed", key: per_edge})


def test_delayed_takes_delay_models_jitter_loss_and_send_every() -> None:
    s = valid(
        {
            "kind": "delayed",
            "delay_model": "uniform",
            "delay_min": 0.1,
            "delay_max": 0.3,
            "jitter": 0.01,
            "loss": 0.2,
            "loss_burst": 2.0,
            "send_every": 3,
            "policy": "hold",
        }
    )
    assert s.channel.kind == "delayed"


# -- delay models --------------------------------------------------------------------------


@pytest.mark.parametrize("model", ["uniform", "random-walk"])
def test_uniform_and_random_walk_need_both_bounds(model: str) -> None:
    message = f"delay_model '{model}' needs channel.delay_min and channel.delay_max (s)"
    assert problems({"delay_model": model}) == {
        "channel.delay_min": Problem("channel.delay_min", None, message),
        "channel.delay_max": Problem("channel.delay_max", None, message),
    }
    assert problems({"delay_model": model, "delay_max": 0.6}) == {
        "channel.delay_min": Problem("channel.delay_min", None, message)
    }


def test_bounds_in_order_and_named_per_edge() -> None:
    got = problems({"delay_model": "uniform", "delay_min": 0.5, "delay_max": 0.2})
    assert got == {
        "channel.delay_max": Problem("channel.delay_max", 0.2, "must be >= channel.delay_min = 0.5")
    }
    highs = [0.9, 0.9, 0.1, 0.9, 0.9, 0.9]
    got = problems({"delay_model": "uniform", "delay_min": 0.2, "delay_max": highs})
    assert got == {
        "channel.delay_max[2]": Problem(
            "channel.delay_max[2]", 0.1, "must be >= channel.delay_min = 0.2"
        )
    }
    # Only the edges with a bounded model are held to their bounds.
    models = ["uniform", "uniform", "constant", "uniform", "uniform", "uniform"]
    assert valid({"delay_model": models, "delay_min": 0.2, "delay_max": highs})


def test_a_random_walk_starts_between_its_bounds() -> None:
    got = problems({"delay_model": "random-walk", "delay_min": 0.6, "delay_max": 0.9})
    assert got == {
        "channel.delay": Problem(
            "channel.delay",
            0.5,
            "the random walk starts at channel.delay, which must lie in [delay_min, "
            "delay_max] = [0.6, 0.9]",
        )
    }
    # uniform draws every delay afresh: its nominal delay may lie anywhere.
    assert valid({"delay_model": "uniform", "delay_min": 0.6, "delay_max": 0.9})
    delays = [0.7, 0.7, 0.7, 0.7, 0.7, 0.5]
    got = problems(
        {"delay_model": "random-walk", "delay_min": 0.6, "delay_max": 0.9, "delay": delays}
    )
    assert list(got) == ["channel.delay[5]"] and got["channel.delay[5]"].value == 0.5


def test_random_walk_knots_are_at_least_a_tick_apart() -> None:
    got = problems(
        {"delay_model": "random-walk", "delay_min": 0.1, "delay_max": 0.9, "delay_period": 0.001}
    )
    assert got == {
        "channel.delay_period": Problem(
            "channel.delay_period", 0.001, "knots at least a tick apart: must be >= sim.dt = 0.01"
        )
    }
    assert valid(
        {"delay_model": "random-walk", "delay_min": 0.1, "delay_max": 0.9, "delay_period": 0.01}
    )


def test_steps_need_rows_with_rising_times() -> None:
    message = "delay_model 'steps' needs rows [t, T]: T (s) for messages sent from t (s) on"
    assert problems({"delay_model": "steps"}) == {
        "channel.delay_steps": Problem("channel.delay_steps", None, message)
    }
    assert problems({"delay_model": "steps", "delay_steps": []}) == {
        "channel.delay_steps": Problem("channel.delay_steps", [], message)
    }
    got = problems({"delay_model": "steps", "delay_steps": [[0.0, 0.1], [2.0, 0.2], [2.0, 0.3]]})
    assert got == {
        "channel.delay_steps[2]": Problem(
            "channel.delay_steps[2]",
            [2.0, 0.3],
            "times must increase from row to row: t = 2 after t = 2",
        )
    }
    rows = [[[0.0, 0.1]]] * 3 + [[[1.0, 0.1], [0.5, 0.2]]] + [[[0.0, 0.1]]] * 2
    got = problems({"delay_model": "steps", "delay_steps": rows})
    assert list(got) == ["channel.delay_steps[3][1]"]
    rows = [[[0.0, 0.1]]] * 5 + [[]]
    got = problems({"delay_model": "steps", "delay_steps": rows})
    assert got == {
        "channel.delay_steps[5]": Problem("channel.delay_steps[5]", [], "at least one row [t, T]")
    }
    # An edge with another model needs no rows of its own.
    models = ["steps"] * 5 + ["constant"]
    assert valid({"delay_model": models, "delay_steps": rows})


def test_rows_are_bounded_by_max_trace_rows(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(linkchecks, "MAX_TRACE_ROWS", 3)
    rows = [[float(t), 0.1] for t in range(4)]
    got = problems({"delay_model": "steps", "delay_steps": rows})
    assert got == {
        "channel.delay_steps": Problem(
            "channel.delay_steps", "4 rows", "at most MAX_TRACE_ROWS = 3 rows (the limit)"
        )
    }
    got = problems({"delay_model": "trace", "trace": rows})
    assert got["channel.trace"].message == "at most MAX_TRACE_ROWS = 3 rows (the limit)"
    assert valid({"delay_model": "steps", "delay_steps": rows[:3]})


# -- traces --------------------------------------------------------------------------------


def test_a_trace_file_name_over_the_api_is_refused() -> None:
    got = problems({"delay_model": "trace", "trace": "delays.csv"})
    assert got == {
        "channel.trace": Problem(
            "channel.trace",
            "delays.csv",
            "a trace file is read only from a scenario file's folder (hrn run, "
            "scenario.load); here, give the rows inline: [[t, delay], ...] or "
            '[[t, "i-j", delay], ...]',
        )
    }


def test_the_trace_model_needs_a_trace_with_rows_for_each_of_its_edges() -> None:
    assert problems({"delay_model": "trace"})["channel.trace"].message == (
        "delay_model 'trace' needs channel.trace: a CSV file (t,delay or t,edge,delay) or its rows"
    )
    got = problems({"delay_model": "trace", "trace": [[0.0, "1-2", 0.3]]})
    assert [p.message for p in got.values()] == [
        "edges 2-3, 3-4, 4-5, 5-6, 6-1 of delay_model 'trace' have no row in the trace"
    ]
    models = ["trace"] * 2 + ["constant"] * 4
    got = problems({"delay_model": models, "trace": [[0.0, "1-2", 0.3]]})
    assert got["channel.trace"].message == "edge 2-3 of delay_model 'trace' has no row in the trace"
    models = ["trace"] + ["constant"] * 5
    assert valid({"delay_model": models, "trace": [[0.0, "2-1", 0.3]]})


def test_trace_rows_name_edges_of_the_graph_in_one_shape() -> None:
    got = problems({"delay_model": "trace", "trace": [[0.0, 0.1], [1.0, "1-2", 0.2]]})
    assert got == {
        "channel.trace": Problem(
            "channel.trace",
            "2 rows",
            'rows of one shape: all [t, delay] (every edge) or all [t, "i-j", delay]',
        )
    }
    rows: list[list[Any]] = [[0.0, f"{i}-{i % 6 + 1}", 0.1] for i in range(1, 7)]
    got = problems({"delay_model": "trace", "trace": [*rows, [0.0, "1-4", 0.1]]})
    assert got == {
        "channel.trace[6]": Problem(
            "channel.trace[6]", [0.0, "1-4", 0.1], "edge '1-4' is not in the graph (graph.edges)"
        )
    }
    got = problems({"delay_model": "trace", "trace": [*rows, [0.0, "1to2", 0.1]]})
    assert got["channel.trace[6]"].message == (
        "an edge is written 'i-j' with 1-based robot ids, got '1to2'"
    )


def test_trace_times_rise_per_edge() -> None:
    rows: list[list[Any]] = [[0.0, f"{i}-{i % 6 + 1}", 0.1] for i in range(1, 7)]
    # Each edge's own times must rise; rows of different edges may interleave.
    assert valid({"delay_model": "trace", "trace": [*rows, [1.0, "1-2", 0.2]]})
    got = problems({"delay_model": "trace", "trace": [*rows, [0.0, "2-1", 0.2]]})
    assert got == {
        "channel.trace": Problem(
            "channel.trace",
            [0.0, 0.2],
            "times must increase from row to row (edge 1-2): t = 0 after t = 0",
        )
    }
    got = problems({"delay_model": "trace", "trace": [[1.0, 0.1], [0.5, 0.2]]})
    assert got == {
        "channel.trace[1]": Problem(
            "channel.trace[1]",
            [0.5, 0.2],
            "times must increase from row to row: t = 0.5 after t = 1",
        )
    }


# -- losses --------------------------------------------------------------------------------


def test_a_burst_chain_must_be_feasible() -> None:
    got = problems({"loss": 0.6, "loss_burst": 1.2})
    assert got == {
        "channel.loss_burst": Problem(
            "channel.loss_burst",
            1.2,
            "with loss = 0.6, bursts must be at least loss / (1 - loss) = 1.5 messages long on "
            "average (P(good -> bad) = loss / ((1 - loss) loss_burst) must be <= 1), or "
            "loss_burst = 1 for independent losses",
        )
    }
    assert valid({"loss": 0.6, "loss_burst": 1.5})
    assert valid({"loss": 0.6, "loss_burst": 1.0})
    assert valid({"loss": 0.5, "loss_burst": 1.0001})
    bursts = [2.0, 2.0, 2.0, 1.1, 2.0, 2.0]
    assert list(problems({"loss": 0.6, "loss_burst": bursts})) == ["channel.loss_burst[3]"]


# -- ring depth ----------------------------------------------------------------------------


def test_the_rings_are_bounded_naming_the_limit_and_the_key() -> None:
    big = MAX_DELAY_SLOTS // 12 * 0.01 + 1.0  # s: more ticks x 12 lanes than the limit
    got = problems({"delay_model": "uniform", "delay_min": 0.1, "delay_max": big})
    ticks = round(big / 0.01)
    assert got["channel.delay_max"].message == (
        f"messages can arrive up to {ticks:,} ticks late at sim.dt = 0.01 s (the largest "
        f"delay + 4 x jitter), so the 12 lane(s) need {12 * ticks:,} delay slots; the limit is "
        f"MAX_DELAY_SLOTS = {MAX_DELAY_SLOTS:,}"
    )
    assert got["channel.delay_max"].value == big
    assert "channel.jitter" in problems({"delay": 0.1, "jitter": big / 4})
    assert "channel.delay_steps" in problems(
        {"delay_model": "steps", "delay_steps": [[0.0, 0.1], [5.0, big]]}
    )
    assert "channel.trace" in problems({"delay_model": "trace", "trace": [[0.0, big]]})
    assert "display.delay" in problems(display={"delay": MAX_DELAY_SLOTS * 0.01 + 1})
    assert "display.command_delay" in problems(
        display={"command_delay": MAX_DELAY_SLOTS * 0.01 + 1}
    )
    # Inactive links have no rings to bound.
    assert valid({"kind": "direct", "delay": 0.0}, display={"rate": 30.0})


def test_the_live_limit_uses_the_same_rule() -> None:
    s = valid({"delay_model": "uniform", "delay_min": 0.1, "delay_max": 20.0})
    assert linkchecks.ring_budget(s, MAX_DELAY_SLOTS, "MAX_DELAY_SLOTS") == []
    (got,) = linkchecks.ring_budget(s, MAX_LIVE_DELAY_SLOTS, "MAX_LIVE_DELAY_SLOTS")
    assert got.field == "channel.delay_max"
    assert got.message.endswith(f"the limit is MAX_LIVE_DELAY_SLOTS = {MAX_LIVE_DELAY_SLOTS:,}")
    assert "24,000 delay slots" in got.message
