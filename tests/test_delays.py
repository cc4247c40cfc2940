"""The draws of a chunk (server/delays.py) and their one-pass loops (server/chunkkernel.py's
``affine_arrivals``, ``walk_lerp`` and ``loss_chain``, run here as Python, so without numba
too): the jitter's truncation draws again what it always drew again, in the same order, and
the loops give numpy's numbers to the bit."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from server import arrivalkernel, chunkkernel, delays, links
from server.delays import JITTER_SPAN
from server.scenario import Scenario

DT = 0.01
TOP = math.nextafter(DT, 0.0)


def masked_refill(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """The truncation as it was first written: every draw outside the span at once, by a
    mask, until none is."""
    z = rng.standard_normal(shape)
    out = np.abs(z) > JITTER_SPAN
    while out.any():
        z[out] = rng.standard_normal(int(out.sum()))
        out = np.abs(z) > JITTER_SPAN
    return z


class Scripted:
    """A stand-in generator: ``standard_normal(n)`` gives the next scripted numbers."""

    def __init__(self, *draws: Any) -> None:
        self.draws = list(draws)
        self.asked: list[int | tuple[int, int]] = []

    def standard_normal(self, n: int | tuple[int, int]) -> np.ndarray:
        self.asked.append(n)
        got = np.array(self.draws.pop(0))
        assert got.size == np.prod(n), (n, got)
        return got.reshape(n)


def test_redraw_draws_again_in_c_order_until_each_is_within_the_span() -> None:
    z = np.array([[5.0, 0.1, -4.5], [0.2, -9.0, 4.0]])
    rng = Scripted([4.5, 1.0, -7.0], [-4.0, 2.0], [-3.0])
    delays.redraw(rng, z, np.array([0, 2, 4]))  # type: ignore[arg-type]
    # cells 0, 2, 4 get 4.5, 1.0, -7.0; 0 and 4 are still outside: -4.0, 2.0; none is then
    # (-4.0 is within: the span is not above)
    assert rng.asked == [3, 2] and rng.draws == [[-3.0]]
    assert z.tolist() == [[-4.0, 0.1, 1.0], [0.2, 2.0, 4.0]]
    delays.redraw(rng, z, np.array([], dtype=np.int64))  # type: ignore[arg-type]
    assert rng.asked == [3, 2]


def test_the_truncation_keeps_draws_at_the_span_and_draws_again_beyond() -> None:
    rng = Scripted([[4.0, -4.5], [-4.0, 0.3]], [1.5])
    z = delays.truncated_normal(rng, (2, 2))  # type: ignore[arg-type]
    assert rng.asked == [(2, 2), 1] and z.tolist() == [[4.0, 1.5], [-4.0, 0.3]]


@pytest.mark.parametrize("seed", [3, 8])
def test_the_truncated_normal_is_the_masked_refill_to_the_bit(seed: int) -> None:
    a, b = (np.random.Generator(np.random.PCG64(seed)) for _ in range(2))
    shape = (128, 1000)  # about 8 draws outside the span
    got, want = delays.truncated_normal(a, shape), masked_refill(b, shape)
    assert (np.abs(want) > 3.9).sum() > 0
    assert got.tobytes() == want.tobytes() and abs(got).max() <= JITTER_SPAN
    assert a.random() == b.random()  # as many draws taken


def numpy_arrivals(
    draws: np.ndarray, scale: np.ndarray, shift: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """What links.Schedule does without the loops: the draws scaled, shifted, then
    ``arrivals_of``."""
    t_j = draws * scale
    t_j += shift
    return delays.arrivals_of(t_j, DT, TOP)


@pytest.mark.parametrize(("every_row", "rows"), [(False, 64), (True, 64), (True, 2)])
def test_the_one_pass_jitter_is_numpys_with_the_same_redraws(every_row: bool, rows: int) -> None:
    lanes = 32_000 // rows  # 32,000 draws: a couple outside the span
    scale = np.linspace(0.0, 0.05, lanes)  # a lane without jitter too
    shift = np.linspace(0.0, 0.2, lanes * (rows if every_row else 1)).reshape(-1, lanes)
    a, b, c = (np.random.Generator(np.random.PCG64(21)) for _ in range(3))
    want = numpy_arrivals(delays.truncated_normal(b, (rows, lanes)), scale, shift)
    assert (np.abs(c.standard_normal((rows, lanes))) > JITTER_SPAN).sum() >= 2
    loop = chunkkernel.affine_arrivals
    got = delays.affine_arrivals(a, True, (rows, lanes), scale, shift, DT, TOP, loop)
    for x, y in zip(got, want, strict=True):
        assert x.dtype == y.dtype and x.tobytes() == y.tobytes()
    assert a.random() == b.random()


def test_the_one_pass_uniform_is_numpys_and_draws_nothing_again() -> None:
    lanes, rows = 300, 40
    lo, hi = np.full(lanes, 0.003), np.linspace(0.004, 0.7, lanes)
    a, b = (np.random.Generator(np.random.PCG64(5)) for _ in range(2))
    want = numpy_arrivals(b.random((rows, lanes)), hi - lo, lo[None, :])
    got = delays.affine_arrivals(a, False, (rows, lanes), hi - lo, lo[None, :], DT, TOP, loop_())
    for x, y in zip(got, want, strict=True):
        assert x.dtype == y.dtype and x.tobytes() == y.tobytes()
    assert (want[0] == 1).any() and (want[0] > 60).any()  # the floor of one tick is reached
    assert a.random() == b.random()  # as many draws taken


def test_the_draws_drawn_again_are_clipped_below_the_tick_as_numpy_clips_them() -> None:
    """Delays of 2.5 ticks exactly (an even tie: rint gives 2, the time within the tick h):
    clipped to the largest time below h, in the loop and where a cell is drawn again."""
    dt = 0.5
    top = math.nextafter(dt, 0.0)
    scale, shift = np.zeros(4), np.full((1, 4), 1.25)
    for first in (0.0, 9.0):  # none outside the span, then every draw outside it
        rng = np.random.Generator(np.random.PCG64(2))
        draws = rng.standard_normal((3, 4))
        draws[...] = first
        scripted = Scripted(draws[0], draws[1], draws[2], *([[0.5] * 12] if first else []))
        loop = chunkkernel.affine_arrivals
        offsets, within = delays.affine_arrivals(
            scripted,
            True,
            (3, 4),
            scale,
            shift,
            dt,
            top,
            loop,  # type: ignore[arg-type]
        )
        assert (offsets == 2).all() and (within == top).all()
        assert scripted.draws == [] and scripted.asked == [4, 4, 4, *([12] if first else [])]


def loop_() -> Any:
    """The loop, refusing to be asked to draw again (a uniform has no span)."""

    def loop(*args: Any) -> Any:
        bad = chunkkernel.affine_arrivals(*args)
        assert args[6] == math.inf and len(bad) == 0
        return bad

    return loop


def channel_schedule(channel: dict[str, Any], loops: bool) -> links.Schedule:
    """A numpy schedule of 5 robots, with the compiled loops' Python code put in when
    ``loops``."""
    s = Scenario.parse(
        {"robots": {"count": 5}, "channel": {"kind": "scattering", "delay": 0.5, **channel}}
    )
    spec = links.LinkSpec.for_channel(s)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(arrivalkernel.KERNEL_ENV, "numpy")
        sch = links.Schedule(spec, s.sim.dt, np.random.SeedSequence(4))
    if loops:
        sch._offsets_loop = chunkkernel.arrival_offsets
        sch._affine_loop = chunkkernel.affine_arrivals
        sch._losses._loop = chunkkernel.loss_chain
        sch._walk._lerp = chunkkernel.walk_lerp
    return sch


WALK = {"delay_model": "random-walk", "delay_min": 0.3, "delay_max": 0.7, "delay_period": 0.05}
MIXED = {
    "delay_model": ["uniform", "constant", "steps", "random-walk", "uniform"],
    "delay_min": 0.2,
    "delay_max": 0.6,
    "delay_steps": [[0.0, 0.4], [3.0, 0.1]],
}


@pytest.mark.parametrize(
    "channel",
    [
        {"jitter": 0.05, "delay": 0.02},
        {"delay_model": "uniform", "delay_min": 0.003, "delay_max": 0.7},
        {"delay_model": "uniform", "delay_min": 0.3, "delay_max": 0.7, "jitter": 0.02},
        {**WALK, "loss": 0.3},
        {**WALK, "jitter": [0.0, 0.02, 0.01, 0.0, 0.03], "loss": 0.2, "loss_burst": 3.0},
        {**MIXED, "jitter": 0.01, "send_every": [1, 2, 1, 3, 1]},
        {**MIXED, "loss": [0.5, 0.0, 0.3, 0.5, 0.2], "loss_burst": [1.5, 1.0, 4.0, 1.0, 2.0]},
        {"loss": 0.5, "loss_burst": 1.5, "send_every": [1, 2, 3, 2, 1]},  # chains that flip
    ],
)
def test_a_schedule_by_the_loops_is_numpys_to_the_bit(channel: dict[str, Any]) -> None:
    fast, slow = channel_schedule(channel, True), channel_schedule(channel, False)
    chunk = fast.chunk
    for k0 in (0, chunk - 3, 3 * chunk + 1, 2 * chunk):  # 2: out of order
        for x, y in zip(fast.block(k0, 40), slow.block(k0, 40), strict=True):
            assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), k0


def walk_spec(delay: float = 500.0) -> links.LinkSpec:
    """Random-walk lanes whose bounds it never reaches in a few blocks (no folding)."""
    s = Scenario.parse(
        {
            "robots": {"count": 4},
            "channel": {
                "kind": "scattering",
                "delay": delay,
                "delay_model": "random-walk",
                "delay_min": 0.0,
                "delay_max": 2 * delay,
                "delay_walk": 0.1,
                "delay_period": 0.5,
            },
        }
    )
    return links.LinkSpec.for_channel(s)


def test_the_walk_at_each_block_is_the_sum_of_the_totals_streams_draws() -> None:
    """Z at knot j * WALK_BLOCK is the sum of the first j rows of the totals' own stream
    (child WALK_TOTALS_PART of the seed) times sqrt(WALK_BLOCK), and T there is
    fold(delay + delay_walk Z)."""
    spec, seed = walk_spec(), np.random.SeedSequence(9, spawn_key=(3,))
    totals = np.random.SeedSequence(9, spawn_key=(3, delays.WALK_TOTALS_PART))
    sums = np.random.Generator(np.random.PCG64(totals)).standard_normal((64, spec.lanes))
    z = np.vstack([np.zeros(spec.lanes), np.cumsum(sums * math.sqrt(delays.WALK_BLOCK), axis=0)])
    sigma = np.array([0.0, 1.0, 2.0]) * delays.WALK_BLOCK * 0.5  # knots 0, 256, 512
    for lerp in (None, chunkkernel.walk_lerp):
        got = np.full((3, spec.lanes), np.nan)
        delays.Walk(spec, seed, lerp).fill(got, sigma)
        want = delays.fold(spec.delay + spec.delay_walk * z[:3], spec.delay_min, spec.delay_max)
        assert got.tobytes() == want.tobytes()


def test_the_walk_takes_the_loop_it_is_given_with_numpys_numbers() -> None:
    spec, seed = walk_spec(0.5), np.random.SeedSequence(4)
    called: list[int] = []

    def lerp(*args: Any) -> None:
        called.append(len(args[1]))
        chunkkernel.walk_lerp(*args)

    sigma = np.arange(300) * 0.01 + 7.0
    got, want = np.zeros((300, spec.lanes)), np.zeros((300, spec.lanes))
    delays.Walk(spec, seed, lerp).fill(got, sigma)
    delays.Walk(spec, seed).fill(want, sigma)
    assert called == [300] and got.tobytes() == want.tobytes()


def test_a_walk_between_equal_bounds_stays_there_whatever_its_step() -> None:
    s = Scenario.parse(
        {
            "robots": {"count": 4},
            "channel": {
                "kind": "scattering",
                "delay": 0.5,
                "delay_model": "random-walk",
                "delay_min": 0.5,
                "delay_max": 0.5,
                "delay_walk": 0.1,
            },
        }
    )
    spec = links.LinkSpec.for_channel(s)
    got = np.zeros((500, spec.lanes))
    delays.Walk(spec, np.random.SeedSequence(1)).fill(got, np.arange(500.0) * 0.37)
    assert (got == 0.5).all()


def test_affine_arrivals_writes_into_either_array_given_and_makes_the_other() -> None:
    """``out`` may give the offsets, the times, both or neither (a schedule's spare arrays,
    one of them still held elsewhere): the same numbers each way, written into what was
    given."""
    shape, dt = (6, 40), 0.01
    top = float(np.nextafter(dt, 0.0))
    scale = np.linspace(0.0, 0.05, shape[1])
    shift = np.linspace(0.0, 0.7, shape[1])[None, :]

    def arrivals(out: tuple[Any, Any]) -> tuple[Any, Any]:
        rng = np.random.Generator(np.random.PCG64(11))
        loop = chunkkernel.affine_arrivals  # as Python: the same draws, row by row
        return delays.affine_arrivals(rng, True, shape, scale, shift, dt, top, loop, out)

    want = arrivals((None, None))
    for given in (
        (np.empty(shape, np.int64), None),
        (None, np.empty(shape)),
        (np.empty(shape, np.int64), np.empty(shape)),
    ):
        got = arrivals(given)
        for x, y, g in zip(got, want, given, strict=True):
            assert x.dtype == y.dtype and x.tobytes() == y.tobytes()
            assert g is None or x is g
