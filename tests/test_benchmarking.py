"""The benchmarks' timer: warm-up apart, the best of the repeats, every call synchronised."""

import pytest

from preco_jax import benchmarking


class _Clock:
    """A clock that each call moves forward by the next of ``durations``."""

    def __init__(self):
        self.now, self.calls = 0.0, []

    def __call__(self):
        return self.now

    def call(self, duration):
        def run():
            self.calls.append(duration)
            self.now += duration
            return duration

        return run


def test_the_first_call_is_timed_apart_and_the_best_repeat_stands_for_the_speed():
    clock = _Clock()
    durations = iter([50.0, 7.0, 3.0, 2.0, 4.0])  # compile, a warm-up, then three repeats
    synced = []
    t = benchmarking.time_calls(
        lambda: clock.call(next(durations))(), 3, warmup=2, sync=synced.append, clock=clock
    )
    assert t.first_s == 50.0 and t.times_s == (3.0, 2.0, 4.0)
    assert t.best_s == 2.0 and t.median_s == 3.0
    assert synced == [50.0, 7.0, 3.0, 2.0, 4.0]  # each call's output waited for


def test_setup_runs_untimed_and_no_warmup_leaves_no_first_time():
    clock = _Clock()
    t = benchmarking.time_calls(
        clock.call(1.0), 2, warmup=0, sync=lambda o: o, setup=clock.call(9.0), clock=clock
    )
    assert t.first_s is None and t.times_s == (1.0, 1.0) and clock.calls == [9.0, 1.0, 1.0]
    with pytest.raises(ValueError, match="repeats >= 1"):
        benchmarking.time_calls(clock.call(1.0), 0)


def test_markdown_table_shows_missing_values_and_rounds():
    rows = [{"a": "x", "b": 12345.6, "c": 0.012345}, {"a": "y", "b": None}]
    text = benchmarking.markdown_table(rows, [("a", "name"), ("b", "rate"), ("c", "frac")])
    assert text.splitlines() == [
        "| name | rate | frac |",
        "| --- | --- | --- |",
        "| x | 12,346 | 0.0123 |",
        "| y | - | - |",
    ]
