"""One variant's channel by half-edge (server/variantchannel.py) against server/channel.py."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from server.variantchannel import VariantChannel
from tests.test_batchchannel import CASES, close, scenario, single


@pytest.mark.parametrize("over", CASES)
def test_a_variant_is_built_as_the_channel_builds_it(over: dict[str, Any]) -> None:
    s = scenario(**over)
    net, ch, x0 = single(s)
    v = VariantChannel.of(s, net, x0, linked=False)
    h = 2 * net.n_edges
    assert v.ticks.dtype == np.int64 and v.ticks.tolist() == ch._ticks.tolist()
    close(v.c_dir, ch._c_dir[:h, 0])
    assert v.energetic == (s.channel.kind == "scattering" and bool(ch._depth))
    if ch._depth:
        want = ch._history_messages(x0).reshape(2, h, 2)
        close(v.history, want)
    else:
        assert not v.history.any()


def test_a_linked_variant_has_a_line_on_every_edge() -> None:
    s = scenario(channel={"delay": [0.0, 0.04, 0.0, 0.0, 0.05, 0.0], "jitter": 0.01})
    net, _, x0 = single(scenario(channel={"delay": 0.0}))
    v = VariantChannel.of(s, net, x0, linked=True)
    assert v.ticks.tolist() == [1, 4, 1, 1, 5, 1] * 2
    assert v.energetic and (v.c_dir != 0).all()
