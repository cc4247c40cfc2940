"""server.figures.identified: operator.png's four panels, the passive band shaded where the
fit says, and the verdict (or why not) under them."""

from __future__ import annotations

import numpy as np
from matplotlib.colors import to_rgb

from server.figures.canvas import png
from server.figures.identified import PASSIVE_COLOUR, draw
from server.identify import Signals, analyze
from tests.loops import proportional_loop, steps

DT = 0.01


def test_a_conclusive_analysis_has_its_band_shaded_and_its_fit_drawn() -> None:
    a = analyze(proportional_loop(steps(9000, DT, seed=3, interval=8.0), DT))
    fig = draw(a, "demo $x$")
    mag, _, _, supply = fig.axes
    assert mag.get_title() == r"demo \$x\$: the operator, proportional"
    assert a.both.passive_band_fit is not None
    spans = [p for p in mag.patches if p.get_facecolor()[:3] == to_rgb(PASSIVE_COLOUR)]
    assert len(spans) == 1
    x0, x1 = spans[0].get_x(), spans[0].get_x() + spans[0].get_width()
    assert (x0, x1) == (0.0, a.both.passive_band_fit)
    labels = [t.get_text() for t in mag.get_legend().get_texts()]
    assert labels[0] == "x: estimate (instrumental)" and labels[2].startswith(
        "fit: K = 0.799, $\\tau$ = 0.3 s"
    )
    assert supply.get_title(loc="left").startswith("passive up to 3.")
    assert np.allclose(supply.lines[2].get_ydata()[-1], a.both.supply[-1])
    assert png(fig)[:4] == b"\x89PNG"


def test_an_inconclusive_analysis_says_why() -> None:
    n = 600
    zero = np.zeros((n, 2))
    fig = draw(analyze(Signals(np.arange(n) * DT, zero, zero, None, DT)), "idle")
    supply = fig.axes[3]
    assert supply.get_title(loc="left").startswith("not conclusive: no excitation: RMS of e = 0 m")
    assert fig.axes[0].get_legend() is None
    assert png(fig)[:4] == b"\x89PNG"
