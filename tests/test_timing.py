"""kpservo.timing.median_time: warm-up calls untimed, then the median of the timed ones."""

from __future__ import annotations

import types

import pytest

from kpservo import timing
from kpservo.timing import median_time


def test_warmup_untimed_then_median_of_repeats(monkeypatch):
    # a clock that each call of fn advances by the next duration: the timings are exact
    durations = iter([5.0, 0.4, 0.1, 0.3, 0.2])  # the first is the warm-up
    now = [0.0]
    monkeypatch.setattr(timing, "time", types.SimpleNamespace(perf_counter=lambda: now[0]))

    def fn():
        now[0] += next(durations)

    med, times = median_time(fn, repeats=4, warmup=1)
    assert times == pytest.approx([0.4, 0.1, 0.3, 0.2])
    assert med == pytest.approx(0.25)


def test_no_repeats_is_an_error():
    with pytest.raises(ValueError, match="repeats must be >= 1"):
        median_time(lambda: None, repeats=0)
