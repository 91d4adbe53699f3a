"""An ordered map in a pool of threads, through Grain, with a bounded read-ahead."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from typing import Any, TypeVar

T = TypeVar("T")
S = TypeVar("S")


def ordered_threaded_map(source: Sequence[T], fn: Callable[[T], S], *, workers: int, buffer: int,
                         batch_size: int | None = None, batch_fn: Callable[[Sequence[S]], Any] | None = None
                         ) -> Iterator[Any]:
    """``fn`` over ``source`` in ``workers`` threads, results in order, at most ``buffer`` ahead.

    With ``batch_size``, consecutive results are grouped (the last group may be short) and
    ``batch_fn`` turns each group into one item. Nothing starts before the first ``next``;
    closing the generator (or leaving it through an exception) stops the threads.
    """
    import grain

    if len(source) == 0:
        return
    ds = grain.MapDataset.source(source).map(fn)
    it = ds.to_iter_dataset(grain.ReadOptions(num_threads=max(1, workers), prefetch_buffer_size=max(1, buffer)))
    if batch_size is not None:
        it = it.batch(batch_size, batch_fn=batch_fn)
    it = iter(it)
    try:
        yield from it
    finally:
        it.close()
