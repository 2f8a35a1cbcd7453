"""The diagnostics scheduler: every stream at its configured rate, never more than one put per tick."""
import itertools

import pytest

from rt.config import ConfigError, ControllerConfig, DiagConfig, LoopConfig
from rt.diagnostics import Diagnostics

KIND = {1: "estimates", 2: "normal_forces", 3: "stability", 4: "timing", 5: "health"}


class _Ctrl:
    def __init__(self, cfg):
        self.config = cfg


def _published(rate_hz, est, stab, timing, health, seconds=4):
    dg = DiagConfig(enabled=True, estimates_hz=est, stability_hz=stab, timing_hz=timing, health_hz=health)
    cfg = ControllerConfig(loop=LoopConfig(rate_hz=rate_hz), diagnostics=dg)
    d = Diagnostics(dg, _Ctrl(cfg), digest="x")
    d._ready = True
    puts = []
    d._publish = lambda kind: puts.append((tick[0], kind))
    d._serve_status = lambda: None
    tick = [0]
    n = int(seconds * rate_hz)
    for k in range(n):
        tick[0] = k
        d.on_tick(k)
    return d, puts, n


def _fits(rate_hz, est, stab, timing, health):
    try:
        DiagConfig(estimates_hz=est, stability_hz=stab, timing_hz=timing, health_hz=health).check_rates(rate_hz)
        return True
    except ConfigError:
        return False


# every combination the config accepts (the rates' sum, after rounding to whole ticks, within the loop's)
GRID = [r for r in itertools.product([1000.0, 500.0], [1, 10, 50, 100, 200, 333, 400, 499], [1, 20, 50, 100, 250],
                                     [0.5, 1, 10], [0.5, 1, 10]) if _fits(*r)]


@pytest.mark.parametrize("rate_hz, est, stab, timing, health", GRID)
def test_every_stream_keeps_its_rate_with_one_put_per_tick(rate_hz, est, stab, timing, health):
    d, puts, n = _published(rate_hz, est, stab, timing, health)
    ticks = [t for t, _ in puts]
    assert len(ticks) == len(set(ticks)), "two puts in one tick"
    per = d.cfg.periods(rate_hz)
    for kind in KIND:
        got = sum(1 for _, k in puts if k == kind)
        releases = sum(1 for t in range(n) if t % per[kind] == dict((k, ph) for _, ph, k in d._sched)[kind])
        assert got >= releases - 1, (KIND[kind], got, releases)      # the last release may still be queued
        # and each sample goes out before the next one of its stream is released
    assert d.overtaken == 0


def test_the_default_rates_publish_in_their_release_tick():
    d, puts, n = _published(1000.0, 50, 50, 1, 1)
    rel = {k: ph for _, ph, k in d._sched}
    per = d.cfg.periods(1000.0)
    assert all(t % per[k] == rel[k] for t, k in puts)


def test_rates_that_cannot_fit_one_put_per_tick_are_a_config_error():
    with pytest.raises(ConfigError, match="more than the loop's 1000 ticks/s"):
        ControllerConfig(diagnostics=DiagConfig(enabled=True, estimates_hz=500, stability_hz=100))
    ControllerConfig(diagnostics=DiagConfig(enabled=False, estimates_hz=500, stability_hz=100))   # off: no check
