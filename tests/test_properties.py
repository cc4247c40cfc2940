"""Rules that hold over a whole space, checked on examples drawn by Hypothesis: the energy
inequality of the scattering scheme, the speed cap, and the ``--set key=value`` parsing.

Example counts are bounded and the draws derandomized, so CI runs the same examples each time
in a few seconds.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import tomli_w
from hypothesis import given, settings
from hypothesis import strategies as st

from server import scenario
from server.operator import saturate
from server.scenario import Scenario
from server.simulation import Simulation

FEW = settings(max_examples=30, deadline=None, derandomize=True, database=None)
SOME = settings(max_examples=15, deadline=None, derandomize=True, database=None)
H = 0.01


@st.composite
def networks(draw: st.DrawFn) -> dict[str, Any]:
    """A small scattering network: 2..5 robots on a random connected graph, random gains,
    impedance and per-edge delays (0..0.25 s), a random accessible set and q_r."""
    n = draw(st.integers(2, 5))
    edges = [[i, draw(st.integers(1, i - 1))] for i in range(2, n + 1)]  # a spanning tree
    pairs = [[i, j] for i in range(1, n + 1) for j in range(i + 1, n + 1)]
    for pair in draw(st.lists(st.sampled_from(pairs), max_size=3, unique_by=tuple)):
        if pair not in edges and pair[::-1] not in edges:
            edges.append(pair)
    e = len(edges)
    gains = st.floats(0.05, 3.0)
    jitter = st.floats(-0.1, 0.1)
    initial = [
        [0.5 + 0.6 * (i % 4) + draw(jitter), 0.5 + 0.6 * (i // 4) + draw(jitter)] for i in range(n)
    ]
    accessible = draw(st.lists(st.integers(1, n), min_size=1, max_size=n, unique=True))
    return {
        "robots": {
            "count": n,
            "initial": initial,
            "offsets": [[0.0, 0.0]] * n,
            "accessible": sorted(accessible),
            "radius": 0.05,
        },
        "graph": {
            "edges": edges,
            "a": draw(st.lists(gains, min_size=e, max_size=e)),
            "b": draw(st.lists(gains, min_size=e, max_size=e)),
        },
        "channel": {
            "kind": "scattering",
            "sigma": draw(st.floats(0.2, 3.0)),
            "delay": [H * d for d in draw(st.lists(st.integers(0, 25), min_size=e, max_size=e))],
            "history": draw(st.sampled_from(["steady", "zero"])),
        },
        "reference": {"position": [draw(st.floats(0.0, 3.5)), draw(st.floats(0.0, 2.5))]},
        "sim": {"plant": "kinematic", "dt": H},
    }


commands = st.lists(st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3)), min_size=1, max_size=4)


@SOME
@given(networks(), commands)
def test_energy_inequality_over_random_networks(data: dict[str, Any], u: list[Any]) -> None:
    """S[k] - S[0] <= W[k] + O(h) (paper eq. totalstrfunc), with the O(h) term bounded by
    what forward Euler adds to a quadratic storage: sum_j |x[j+1] - x[j]|^2 / (2m)."""
    s = Scenario.parse(data)
    sim = Simulation(s)
    ticks = 150
    per = ticks // len(u)
    rows = np.array(
        [sim.step(u[min(k // per, len(u) - 1)]).row for k in range(ticks)] + [sim.sample().row]
    )
    n, m = s.robots.count, len(s.robots.accessible)
    x = rows[:, 5 : 5 + 4 * n]
    euler = np.concatenate([[0.0], np.cumsum((np.diff(x, axis=0) ** 2).sum(axis=1))]) / (2 * m)
    storage = rows[:, -3] + rows[:, -2]
    excess = storage - storage[0] - rows[:, -1]
    # euler is h^2 sum_j |v_j|^2 / (2m): O(h) over a fixed time, as the paper allows
    assert (excess <= euler + 1e-12).all(), (excess - euler).max()


speeds = st.floats(1e-3, 2.0)
components = st.floats(-5.0, 5.0)


def two_free_robots(vmax: float) -> Simulation:
    """Two accessible robots at one q (so no coupling acts), bodies apart, speed cap vmax."""
    return Simulation(
        Scenario.parse(
            {
                "robots": {
                    "count": 2,
                    "initial": [1.5, 1.2],
                    "offsets": [[0.0, 0.0], [0.3, 0.0]],
                    "accessible": [1, 2],
                    "max_speed": vmax,
                },
                "graph": {"edges": [[1, 2]]},
                "channel": {"kind": "direct", "delay": 0.0},
                "sim": {"plant": "kinematic", "dt": H},
            }
        )
    )


@FEW
@given(components, components, speeds)
def test_speed_cap_keeps_the_direction_and_caps_the_length(
    vx: float, vy: float, vmax: float
) -> None:
    for capped in (saturate(vx, vy, vmax), tuple(_applied(vx, vy, vmax))):
        speed = math.hypot(vx, vy)
        got = math.hypot(*capped)
        assert got <= vmax + 1e-12  # (the core's is read back from positions: rounding)
        if speed <= vmax:  # identity below the cap
            assert math.isclose(capped[0], vx, abs_tol=1e-12)
            assert math.isclose(capped[1], vy, abs_tol=1e-12)
        else:  # on the cap, same direction
            assert math.isclose(got, vmax, abs_tol=1e-12)
            assert math.isclose(capped[0] * speed, vx * got, abs_tol=1e-9)
            assert math.isclose(capped[1] * speed, vy * got, abs_tol=1e-9)


def _applied(vx: float, vy: float, vmax: float) -> np.ndarray:
    """The velocity the core gave robot 1 for the command (vx, vy) (m/s)."""
    sim = two_free_robots(vmax)
    q0 = sim.q
    sim.step((vx, vy))
    step: np.ndarray = (sim.q - q0)[0] / H
    return step


# -- --set key=value ---------------------------------------------------------------------------

keys = st.lists(st.from_regex(r"[a-z][a-z_]{0,8}", fullmatch=True), min_size=1, max_size=3).map(
    ".".join
)
scalars = (
    st.integers(-(10**9), 10**9)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.booleans()
    | st.text(st.characters(codec="utf-8", exclude_categories=("Cs", "Cc")), max_size=12)
)
values = scalars | st.lists(st.integers(-100, 100) | st.floats(-10, 10), max_size=4)


@FEW
@given(keys, values)
def test_set_parses_what_toml_writes(key: str, value: Any) -> None:
    """key=<value written as TOML> reads back as (key, value), and lands at the dotted key."""
    text = tomli_w.dumps({"v": value}).partition("=")[2].strip()
    assert scenario.parse_override(f"{key}={text}") == (key, value)
    assert scenario.parse_override(f"  {key} = {text}  ") == (key, value)
    node: Any = scenario.apply_overrides({}, [f"{key}={text}"])
    for part in key.split("."):
        node = node[part]
    assert node == value


bare = st.from_regex(r"[a-z][a-z-]{0,10}", fullmatch=True).filter(
    lambda s: s not in ("true", "false", "inf", "nan")
)


@FEW
@given(bare)
def test_set_keeps_a_bare_word_as_a_string(word: str) -> None:
    assert scenario.parse_override(f"sim.plant={word}") == ("sim.plant", word)


@FEW
@given(st.floats(0.0, 5.0))
def test_set_channel_delay_reaches_the_scenario(delay: float) -> None:
    s = scenario.loads("", overrides=[f"channel.delay={delay!r}"])
    assert s.channel.delay == delay
