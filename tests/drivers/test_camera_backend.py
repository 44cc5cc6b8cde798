"""What the real camera backends share: frame counters that wrap, and typed URL parameters."""

import pytest
from hypothesis import given
from hypothesis import strategies as st

from mocapd.daemon.core.errors import ConfigError
from mocapd.drivers.backend import FrameCounter, flag, positive_int, size_px, url_params


def gvsp_ids(start: int, n: int) -> list[int]:
    """GigE Vision block ids from ``start`` on: 1..65535, 0 skipped."""
    return [(start - 1 + i) % 65535 + 1 for i in range(n)]


def test_gige_vision_block_ids_wrap_from_65535_to_1():
    counter = FrameCounter(65535)
    ids = [counter.unwrap(raw) for raw in gvsp_ids(65533, 6)]
    assert ids == [65533, 65534, 65535, 65536, 65537, 65538]


@given(st.integers(1, 65535), st.lists(st.integers(1, 300), min_size=1, max_size=60))
def test_gaps_survive_any_number_of_wraps(start, steps):
    counter = FrameCounter(65535)
    counter.unwrap(start)
    position = start
    for step in steps:
        position += step
        assert counter.unwrap(gvsp_ids(position, 1)[0]) == position


def test_a_repeat_is_none_a_restart_goes_on_by_one_and_a_reopen_continues():
    counter = FrameCounter(2**32)
    assert [counter.unwrap(r) for r in (10, 11, 11, 12)] == [10, 11, None, 12]
    assert counter.unwrap(3) == 13  # far behind: the device restarted its counter
    counter.restart()
    assert [counter.unwrap(r) for r in (0, 1)] == [14, 15]


def test_a_counter_wider_than_its_period_is_taken_as_never_wrapping():
    counter = FrameCounter(65535)
    assert [counter.unwrap(r) for r in (65534, 70000, 70002)] == [65534, 70000, 70002]
    unwrapped = FrameCounter(None)
    assert [unwrapped.unwrap(r) for r in (5, 2**40, 2**40 + 3)] == [5, 2**40, 2**40 + 3]


def test_url_params_are_typed_and_checked():
    parsers = {"size": size_px, "n": positive_int, "on": flag}
    assert url_params("x://a?size=640x480&n=3&on=no", parsers) == {"size": (640, 480), "n": 3, "on": False}
    assert url_params("x://a", parsers) == {}
    for url, message in [
        ("x://a?colour=red", "unknown parameter 'colour' .known: n, on, size"),
        ("x://a?n=1&n=2", "'n' is given twice"),
        ("x://a?size=640", "size='640': expected WIDTHxHEIGHT"),
        ("x://a?n=-2", "n='-2': expected a positive integer"),
        ("x://a?on=maybe", "on='maybe': expected 1 or 0"),
    ]:
        with pytest.raises(ConfigError, match=message):
            url_params(url, parsers)
