"""The handlers that decide what a dataset does with a bad shard or sample: a data error
stops the run by default, naming the shard, and is skipped only when asked, and then counted
and logged, never dropped silently (kraken.errors.ShardError is the error).

A handler follows WebDataset's convention (`webdataset.handlers`): it is called with the
exception and either raises it (stop), or returns True (skip the shard or sample and go on).
The default, `reraise`, stops and names the shard; `skip` is the visible alternative, and the
datasets count what was skipped (`ErrorCounts`, reported through the batches; see
kraken.data.position.PositionTracker.errors).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable

__all__ = ["ErrorCounts", "reraise", "skip", "resolve_handler", "PICKLE_SUFFIXES"]

log = logging.getLogger(__name__)

# Member suffixes whose readers unpickle (webdataset's .pyd/.pickle decoders, torch.save).
# A shard holding one is refused outright rather than ignored like other unknown members:
# it was not written by the kraken pipeline, and nothing in it can be trusted.
PICKLE_SUFFIXES = ("pyd", "pickle", "pkl", "pt", "pth")


def reraise(exn: Exception) -> bool:
    """The default handler: stop, raising the error (which names the shard)."""
    raise exn


def skip(exn: Exception) -> bool:
    """Skip the bad shard or sample and go on; the dataset counts it and logs a warning."""
    return True


def resolve_handler(handler: str | Callable[[Exception], bool]) -> Callable[[Exception], bool]:
    """ "raise" -> reraise, "skip" -> skip, or a callable in webdataset's handler convention."""
    if handler == "raise":
        return reraise
    if handler == "skip":
        return skip
    if callable(handler):
        return handler
    raise ValueError(f"handler should be 'raise', 'skip' or a callable(exception) -> bool, got {handler!r}")


@dataclasses.dataclass
class ErrorCounts:
    """What one stream (rank, worker) skipped so far: shards and samples, with messages.

    Attributes:
      shards: number of shards skipped whole.
      samples: number of single samples skipped (shards that were read but held a bad sample).
      messages: the first MAX_MESSAGES error messages.
    """

    MAX_MESSAGES = 100
    shards: int = 0
    samples: int = 0
    messages: tuple[str, ...] = ()

    def add(self, err: Exception, *, whole_shard: bool) -> None:
        if whole_shard:
            self.shards += 1
        else:
            self.samples += 1
        if len(self.messages) < self.MAX_MESSAGES:
            self.messages = (*self.messages, str(err))
        log.warning("skipped %s: %s", "shard" if whole_shard else "sample", err)

    def snapshot(self) -> tuple[int, int, tuple[str, ...]]:
        return (self.shards, self.samples, self.messages)
