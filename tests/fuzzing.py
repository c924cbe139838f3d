"""What the fuzz tests (tests/test_fuzz_*.py) share: hypothesis as the source of a mutation's
choices, and a meter of the memory a decoder takes."""

from __future__ import annotations

import tracemalloc
from collections.abc import Callable, Sequence
from typing import TypeVar

from hypothesis import strategies as st

from shared.wire import WireError

T = TypeVar("T")


class Drawn:
    """A mutation's choices drawn by hypothesis."""

    def __init__(self, data: st.DataObject) -> None:
        self.data = data

    def integer(self, lo: int, hi: int) -> int:
        return self.data.draw(st.integers(lo, hi))

    def pick(self, options: Sequence[T]) -> T:
        return self.data.draw(st.sampled_from(options))

    def raw(self, size: int) -> bytes:
        return self.data.draw(st.binary(min_size=size, max_size=size))


def peak_bytes(fn: Callable[[], object]) -> int:
    """The most memory Python and numpy held at once (beyond what they held before) during fn()."""
    tracemalloc.start()
    try:
        fn()
    except WireError:
        pass
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    return peak
