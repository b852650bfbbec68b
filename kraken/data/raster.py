"""Sparse rasters in a batch: what crosses from loader worker to trainer and device, and the one
call that expands them there into the dense tensors the model reads.

    batch = batch.to("cuda", non_blocking=True)      # the raster stays sparse: ~5 bytes a
    raster_map, raster_velocity = batch.rasters()    # non-zero pixel, expanded on the GPU

A dense raster is 3.7 MB (11 uint8 + 6 int16 planes of 400 x 400) of which ~3 % of the map
and ~0.1 % of the velocity is not zero. RasterBatch holds each sample's non-zero entries
(kraken.format.SparseRaster, which is also how raster.ktb stores them): int32 flat indices and
their values, 5 bytes a map pixel and 6 a velocity pixel, ~0.2 MB a scene instead of 3.7 MB.

`RasterBatch.expand()` gives exactly the dense tensors collate gives for dense samples, bit
for bit: on an accelerator with torch ops (zeros, then one indexed write per array); on the
CPU with numpy, sample by sample. On the CPU, fresh 113 + 123 MB tensors a batch of 64 cost
more in page faults (~120 ms here) than the expansion itself, so `expand(reuse=True)` (what
the model's input step uses) writes into buffers kept from the previous batches: a buffer is
taken again only once nothing refers to it any more (CPython's reference count of the numpy
array every tensor view of it holds), and then only the entries it was filled with are
cleared. Callers that keep or modify the dense tensors in place should expand without reuse.
"""

from __future__ import annotations

import collections
import dataclasses
import sys
import threading
from collections.abc import Sequence

import numpy as np
import torch
import torch.utils.data

from kraken.format.sample import NUM_MAP_CHANNELS, NUM_VELOCITY_CHANNELS, SparseRaster

__all__ = ["RasterBatch", "collate_rasters", "shared_empty"]


def shared_empty(shape: tuple, dtype: torch.dtype) -> torch.Tensor:
    """An empty tensor, in shared memory when made in a DataLoader worker.

    A batch leaves a worker through shared memory; a tensor that is not there already is copied
    into it, so what is large is made there in the first place, as torch's default_collate does.
    """
    if torch.utils.data.get_worker_info() is None:
        return torch.empty(shape, dtype=dtype)
    elem = torch.empty(0, dtype=dtype)
    storage = elem._typed_storage()._new_shared(int(np.prod(shape)), device="cpu")
    return elem.new(storage).resize_(*shape)


def _concat(arrays: list[np.ndarray], dtype: torch.dtype) -> torch.Tensor:
    out = shared_empty((sum(len(a) for a in arrays),), dtype)
    if len(out):
        np.concatenate(arrays, out=out.numpy())
    return out


def _offsets(arrays: list[np.ndarray]) -> torch.Tensor:
    out = np.zeros(len(arrays) + 1, np.int64)
    np.cumsum([len(a) for a in arrays], out=out[1:])
    return torch.from_numpy(out)


_ARRAYS = (  # (name, dense dtype, channels)
    ("map", torch.uint8, NUM_MAP_CHANNELS),
    ("velocity", torch.int16, NUM_VELOCITY_CHANNELS),
)


@dataclasses.dataclass
class RasterBatch:
    """The sparse rasters of B samples, back to back.

    Attributes:
      size: S, the rasters' side in pixels.
      map_index: int32 (N,) each sample's flat indices into its (11, S, S) map, increasing.
      map_value: uint8 (N,) the values there.
      map_offsets: int64 (B + 1,) sample i owns entries map_offsets[i]:map_offsets[i + 1]
        (kept on the CPU by `to`: the CPU expansion slices by them, the device one needs only
        their differences, taken once here).
      velocity_index, velocity_value, velocity_offsets: the same for the (6, S, S) velocity,
        int32 / int16 / int64.
    """

    size: int
    map_index: torch.Tensor
    map_value: torch.Tensor
    map_offsets: torch.Tensor
    velocity_index: torch.Tensor
    velocity_value: torch.Tensor
    velocity_offsets: torch.Tensor

    def __len__(self) -> int:
        return len(self.map_offsets) - 1

    @property
    def device(self) -> torch.device:
        return self.map_index.device

    @property
    def nbytes(self) -> int:
        """Bytes of all its tensors (what crosses from worker to trainer and to the device)."""
        return sum(t.numel() * t.element_size() for t in self._tensors().values())

    def _tensors(self) -> dict[str, torch.Tensor]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "size"}

    def _map(self, fn, offsets_too: bool = True) -> RasterBatch:
        return dataclasses.replace(
            self, **{name: fn(t) for name, t in self._tensors().items() if offsets_too or not name.endswith("_offsets")}
        )

    def pin_memory(self) -> RasterBatch:
        return self._map(lambda t: t.pin_memory())

    def to(self, device, non_blocking: bool = False) -> RasterBatch:
        """A copy with the entries on `device` (the offsets stay on the CPU, see the attributes)."""
        return self._map(lambda t: t.to(device, non_blocking=non_blocking), offsets_too=False)

    def expand(self, *, reuse: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """The dense rasters on this batch's device: uint8 (B, 11, S, S) and int16 (B, 6, S, S).

        Args:
          reuse: on the CPU, write into buffers of earlier batches that nothing refers to any
            more (see the module docstring); ignored on other devices, whose caching
            allocators make fresh tensors cheap. Do not modify the result in place then.
        """
        if self.device.type == "cpu":
            return self._expand_numpy(reuse)
        return self._expand_torch()

    def _expand_torch(self) -> tuple[torch.Tensor, torch.Tensor]:
        b, s, device = len(self), self.size, self.device
        out = []
        for name, dtype, channels in _ARRAYS:
            index, value = getattr(self, f"{name}_index"), getattr(self, f"{name}_value")
            plane = channels * s * s
            dense = torch.zeros(b * plane, dtype=dtype, device=device)
            counts = torch.diff(getattr(self, f"{name}_offsets")).to(device, non_blocking=True)
            # Each entry's sample, as the start of its plane: output_size spares a device sync.
            base = torch.repeat_interleave(
                torch.arange(b, device=device, dtype=torch.int64) * plane, counts, output_size=len(index)
            )
            dense[base + index] = value
            out.append(dense.view(b, channels, s, s))
        return out[0], out[1]

    def _expand_numpy(self, reuse: bool) -> tuple[torch.Tensor, torch.Tensor]:
        b, s = len(self), self.size
        out = []
        for name, _dtype, channels in _ARRAYS:
            index = getattr(self, f"{name}_index").numpy()
            value = getattr(self, f"{name}_value").numpy()
            offsets = getattr(self, f"{name}_offsets").numpy()
            shape = (b, channels * s * s)
            dense = _BUFFERS.take(shape, value.dtype, (index, offsets)) if reuse else np.zeros(shape, value.dtype)
            for i in range(b):
                a, z = offsets[i], offsets[i + 1]
                dense[i][index[a:z]] = value[a:z]
            out.append(torch.from_numpy(dense).view(b, channels, s, s))
        return out[0], out[1]


def _references(entry: list) -> int:
    return sys.getrefcount(entry[0])


# What _references counts for an array only its pool entry holds (measured, as in
# kraken.format.members: what the interpreter counts for an argument differs between versions).
_UNSHARED = _references([np.empty(0), None])


class _DenseBuffers:
    """Dense raster arrays kept for reuse on the CPU (see the module docstring)."""

    def __init__(self, per_shape: int = 2):
        self.per_shape = per_shape
        self._pools: dict = collections.defaultdict(list)  # (shape, dtype) -> [[array, (index, offsets)], ...]
        self._lock = threading.Lock()

    def take(self, shape: tuple, dtype: np.dtype, filled_with: tuple) -> np.ndarray:
        """A zero array of `shape` that the caller fills at `filled_with` (index, offsets)."""
        with self._lock:
            pool = self._pools[(shape, np.dtype(dtype))]
            for entry in pool:
                if _references(entry) == _UNSHARED:
                    array, (index, offsets) = entry
                    for i in range(shape[0]):  # clear what the last batch set
                        array[i][index[offsets[i] : offsets[i + 1]]] = 0
                    entry[1] = filled_with
                    return array
            array = np.zeros(shape, dtype)
            if len(pool) >= self.per_shape:
                pool.pop(0)  # still in use: its owner frees it
            pool.append([array, filled_with])
            return array


_BUFFERS = _DenseBuffers()


def collate_rasters(rasters: Sequence[SparseRaster]) -> RasterBatch:
    """Stacks the sparse rasters of a batch (in shared memory inside a DataLoader worker).

    Raises:
      ValueError: rasters of different sizes.
    """
    sizes = {r.size for r in rasters}
    if len(sizes) != 1:
        raise ValueError(f"rasters should all have one size, got sizes {sorted(sizes)}")
    parts = {}
    for name, _, _ in _ARRAYS:
        index = [getattr(r, f"{name}_index") for r in rasters]
        value = [getattr(r, f"{name}_value") for r in rasters]
        parts[f"{name}_index"] = _concat(index, torch.int32)
        parts[f"{name}_value"] = _concat(value, torch.uint8 if name == "map" else torch.int16)
        parts[f"{name}_offsets"] = _offsets(index)
    return RasterBatch(size=sizes.pop(), **parts)
