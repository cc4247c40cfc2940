"""The compiled batch tick (server/batchkernel.py) against single Simulations and the numpy
batch, and its choice and refusal.

The compiled loops need numba (the ``numba`` extra): without it the tests of the loops
skip and only the choice and the refusal run. The randomized batches are test_batch's:
each variant its own kind, delays per edge, history, gains, sigma, initial state, offsets,
speed cap and seed, one family per batch (a fixed reference, a moving one, the link layer,
the human links), every number of every tick to 1e-12.
"""

from __future__ import annotations

import importlib
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from server import batchkernel
from server.batch import BatchSimulation
from server.batchchannel import Lines
from server.batchrun import KERNEL_ENV, kernel_of, run_many
from server.scenario import Scenario
from server.simulation import Simulation
from tests.test_batch import FAMILY_CASES, SOME, batch_of, close, scenario
from tests.test_batchrun import _scenario, assert_same

try:
    importlib.import_module("numba")
    HAVE_NUMBA = True
except ImportError:
    HAVE_NUMBA = False

needs_numba = pytest.mark.skipif(not HAVE_NUMBA, reason="the numba extra is not installed")


def compare(scenarios: list[Scenario], ticks: int, seed: int = 0, scale: float = 0.05) -> None:
    """The compiled batch, the numpy batch and the single simulations side by side."""
    fast = BatchSimulation(scenarios, kernel="numba")
    ref = BatchSimulation(scenarios)
    sims = [Simulation(s) for s in scenarios]
    assert fast.kernel == "numba" and ref.kernel == "numpy"
    close(fast.s0, [s.s0 for s in sims])
    rng = np.random.default_rng(seed)
    for k in range(ticks):
        for i, sim in enumerate(sims):
            close(fast.shown[i], sim.shown_view)
            close(fast.qr[i], sim.qr_view)
        u = rng.normal(0.0, scale, (fast.K, 2))
        rows = fast.step(u)
        close(rows, ref.step(u), f"tick {k}: the numpy batch")
        for i, sim in enumerate(sims):
            close(rows[i], sim.step(u[i]).row, f"tick {k}")
            close(fast.state[i], sim.state)
            close(fast.z[i], sim.z_view)
    for got, sim in zip(fast.link_summaries(), sims, strict=True):
        want = sim.link_summary()
        assert (got is None) == (want is None)
        if got is not None and want is not None:
            assert got["dissipated"] == pytest.approx(want["dissipated"], rel=1e-12, abs=1e-12)


# -- the choice ------------------------------------------------------------------------------


def test_an_unknown_kernel_is_named_with_the_valid_ones() -> None:
    with pytest.raises(ValueError, match=r"kernel: expected one of numpy, numba, got 'fortran'"):
        batchkernel.check("fortran")
    with pytest.raises(ValueError, match="'fortran'"):
        BatchSimulation([scenario()], kernel="fortran")
    with pytest.raises(ValueError, match="'fortran'"):
        run_many([scenario()], kernel="fortran")
    assert batchkernel.check("numpy") == "numpy"


def test_without_numba_the_compiled_kernel_says_how_to_get_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    def missing(name: str) -> Any:
        raise ImportError(f"No module named {name!r}")

    batchkernel.loops.cache_clear()
    monkeypatch.setattr(batchkernel.importlib, "import_module", missing)
    try:
        with pytest.raises(batchkernel.KernelUnavailable, match=r"pip install -e '\.\[numba\]'"):
            BatchSimulation([scenario()], kernel="numba")
        with pytest.raises(batchkernel.KernelUnavailable, match="needs numba"):
            batchkernel.check("numba")  # the check itself, not only what it guards
        # the numpy path needs nothing
        assert BatchSimulation([scenario()]).kernel == "numpy"
    finally:
        batchkernel.loops.cache_clear()


def test_the_kernel_comes_from_the_argument_else_the_environment(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv(KERNEL_ENV, raising=False)
    assert kernel_of(None) == "numpy"
    monkeypatch.setenv(KERNEL_ENV, "numba")
    assert kernel_of(None) == "numba" and kernel_of("numpy") == "numpy"
    monkeypatch.setenv(KERNEL_ENV, "")
    assert kernel_of(None) == "numpy"
    monkeypatch.setenv(KERNEL_ENV, "cuda")
    with pytest.raises(ValueError, match="'cuda'"):
        run_many([scenario()])


def test_every_loop_is_compiled_cached_without_fast_math_or_bounds_checks(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """What numba is asked for, by a stand-in that records it (so this holds with
    NUMBA_DISABLE_JIT=1 too, as under mutation testing): fast-math would reassociate sums
    and give a variant other bits beside other batch mates."""
    asked: list[tuple[str, dict[str, Any]]] = []

    class Numba:
        @staticmethod
        def njit(**options: Any) -> Any:
            def wrap(f: Any) -> Any:
                asked.append((f.__name__, options))
                return f

            return wrap

    def import_module(name: str) -> Any:
        if name != "numba":
            raise ImportError(f"No module named {name!r}")
        return Numba

    batchkernel.loops.cache_clear()
    monkeypatch.setattr(batchkernel.importlib, "import_module", import_module)
    try:
        got = batchkernel.loops()
        names = ["rings_read", "rings_write", "ring_write", "channel", "integrate"]
        names += ["begin_row", "proportional"]
        assert sorted(got) == sorted(names)
        assert all(got[name] is getattr(batchkernel, name) for name in names)
        assert batchkernel.compile_loop(batchkernel.channel) is batchkernel.channel
        want = {"cache": True, "fastmath": False, "boundscheck": False}
        assert sorted(name for name, _ in asked) == sorted([*names, "channel"])
        assert all(options == want for _, options in asked)
    finally:
        batchkernel.loops.cache_clear()


# -- the loops -------------------------------------------------------------------------------


@needs_numba
@pytest.mark.parametrize("family", FAMILY_CASES)
def test_each_family_equals_single_runs(family: str) -> None:
    compare([scenario(**c) for c in FAMILY_CASES[family]], ticks=16)


@needs_numba
def test_paper_delay_variants_over_many_ticks() -> None:
    """Lines of 20 to 50 ticks side by side (``Rings``), past the longest, speed capped."""
    scenarios = [
        scenario(graph={"a": a}, channel={"delay": d}, robots={"max_speed": cap})
        for a, d, cap in [(0.2, 0.5, 0.01), (2.0, 0.2, 0.3), (1.0, 0.5, 0.05)]
    ]
    fast = BatchSimulation(scenarios, kernel="numba")
    assert fast.channel._rings is not None and fast._perm is not None
    compare(scenarios, ticks=130, scale=0.02)


@needs_numba
def test_one_delay_for_all_reads_the_ring_in_place() -> None:
    scenarios = [scenario(graph={"a": a}, channel={"delay": 0.05}) for a in (0.2, 1.0, 2.5)]
    assert BatchSimulation(scenarios, kernel="numba").channel._in_place
    compare(scenarios, ticks=25)


@needs_numba
def test_one_line_length_beside_direct_rows_is_rewritten_by_the_ring_write() -> None:
    """Lines of one tick beside edges without a delay: one length for every line (a plain
    ring), but not read in place, since the direct rows fill their messages from the
    neighbours' state (``Lines.write_from``, the compiled ``ring_write``)."""
    delay = [0.01, 0.0, 0.01, 0.01, 0.0, 0.01]
    scenarios = [scenario(graph={"a": a}, channel={"delay": delay}) for a in (0.3, 1.5)]
    channel = BatchSimulation(scenarios, kernel="numba").channel
    assert channel._lines is not None and channel._lines.uniform and not channel._in_place
    assert channel._rings is None
    compare(scenarios, ticks=12)


@needs_numba
@SOME
@given(batch_of(("fixed",)), st.integers(0, 1000))
def test_variants_with_a_fixed_reference_equal_single_runs(
    scenarios: list[Scenario], seed: int
) -> None:
    compare(scenarios, ticks=20, seed=seed)


@needs_numba
@SOME
@given(batch_of(("steps", "multisine", "path")), st.integers(0, 1000))
def test_moving_references_equal_single_runs(scenarios: list[Scenario], seed: int) -> None:
    compare(scenarios, ticks=60, seed=seed)


@needs_numba
@SOME
@given(batch_of(("links",)), st.integers(0, 1000))
def test_the_link_layer_equals_single_runs(scenarios: list[Scenario], seed: int) -> None:
    compare(scenarios, ticks=40, seed=seed)


@needs_numba
@SOME
@given(batch_of(("display", "commands")), st.integers(0, 1000))
def test_the_human_links_equal_single_runs(scenarios: list[Scenario], seed: int) -> None:
    compare(scenarios, ticks=30, seed=seed)


@needs_numba
@SOME
@given(
    st.lists(st.integers(0, 7), min_size=1, max_size=24),
    st.integers(1, 5),
    st.integers(0, 1000),
)
def test_rings_give_what_the_numpy_lines_give(ticks: list[int], kk: int, seed: int) -> None:
    """Random line lengths per (half-edge, variant), 0 among them, random histories and
    messages: each tick the same reads as ``Lines``, and the partner's message filed."""
    loops = batchkernel.loops()
    rng = np.random.default_rng(seed)
    hh = 2 * (1 + len(ticks) % 4)
    d = rng.choice(np.array(ticks), size=(hh, kk)).astype(np.int64)
    shape = (2, hh, 2, kk)
    hist = rng.normal(size=shape)
    partner = rng.permutation(hh).astype(np.int64)
    rings = batchkernel.Rings(d, hist)
    lines = Lines(np.broadcast_to(d[None, :, None, :], shape).reshape(-1), hist.reshape(-1), shape)
    got, want = np.empty(shape), np.empty(shape)
    for _ in range(2 * int(d.max()) + 3):
        rings.read(got, loops)
        lines.read(want.reshape(-1))
        line = (d > 0)[None, :, None, :]  # what a line of no ticks gives is never read
        assert np.array_equal(np.where(line, got, 0.0), np.where(line, want, 0.0))
        msg = rng.normal(size=shape)
        rings.write(msg, partner, loops)
        lines.write(np.ascontiguousarray(msg[:, partner]).reshape(-1))


# -- whole runs ------------------------------------------------------------------------------


@needs_numba
def test_run_many_on_the_kernel_equals_the_numpy_path() -> None:
    scenarios = [
        _scenario(),
        _scenario(graph={"a": 0.5}, channel={"delay": 0.3}, operator={"noise": 0.02}),
        _scenario(channel={"kind": "delayed", "delay": 0.05}, sim={"seed": 4}),
        _scenario(channel={"loss": 0.1, "delay": 0.2}, graph={"a": 1.0}),
        _scenario(reference={"motion": "steps", "interval": 0.6, "jump": [0.1, 0.2], "moves": 2}),
        _scenario(channel={"kind": "direct", "delay": 0.0}, robots={"max_speed": 0.05}),
    ]
    want = run_many(scenarios, keep_rows=True, kernel="numpy")
    got = run_many(scenarios, keep_rows=True, kernel="numba")
    for a, b in zip(got, want, strict=True):
        assert a.path == "batch"
        assert_same(a.summary, b.summary)
        assert a.rows is not None and b.rows is not None
        close(a.rows, b.rows)


@needs_numba
def test_a_runs_numbers_are_its_own_on_the_kernel_too() -> None:
    import json

    mates = [
        _scenario(graph={"a": a}, channel={"delay": d}, operator={"noise": 0.01})
        for a, d in [(0.5, 0.1), (2.0, 0.3), (1.0, 0.0), (3.0, 0.25), (0.2, 0.5)]
    ]
    alone = run_many(mates[:1], keep_rows=True, kernel="numba")[0]
    among = run_many(mates, keep_rows=True, kernel="numba")[0]
    last = run_many(mates[::-1], keep_rows=True, kernel="numba")[-1]
    want = json.dumps(alone.summary)
    assert json.dumps(among.summary) == want and json.dumps(last.summary) == want
    assert alone.rows is not None and among.rows is not None and last.rows is not None
    assert np.array_equal(among.rows, alone.rows) and np.array_equal(last.rows, alone.rows)
