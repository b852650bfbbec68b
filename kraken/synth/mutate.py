"""Seeded mutations of WOMD records (Scenario and tf.Example) and of TFRecord files, for fuzzing.

Content mutators take one record's bytes and return other bytes; framed again by the TFRecord
writer they are invalid content under a valid CRC. Framing mutators take a whole TFRecord
file's bytes and break its framing (a length, a CRC, the end of the file).

Every mutator is a pure function `(data, rng) -> bytes` (`splice` also takes a donor record):
the same bytes and the same generator state give the same result, and the result always
differs from the input. The structural mutators find real field headers by walking the wire
format down one random chain of nested messages (the schema tables below); a change inside a
nested message rewrites the length prefixes of the messages around it, so only the mutated
field is wrong and the decoder meets it where it is, not as an overrun at the top.
"""

from __future__ import annotations

import dataclasses
import struct
from collections.abc import Callable, Iterable, Iterator

import numpy as np

from kraken.womd import wire
from kraken.womd.encode import MESSAGE_CHILDREN
from kraken.womd.records import record_format
from kraken.womd.tfrecord import masked_crc
from kraken.womd.wire import FIXED32, FIXED64, LEN, VARINT, WireError

__all__ = [
    "MUTATORS",
    "FRAMING_MUTATORS",
    "DONOR_MUTATORS",
    "HUGE_LENGTHS",
    "EXTREME_VARINTS",
    "PACKED_CLAIM",
    "mutate",
    "mutant_at",
    "mutants",
]

# Message type -> {field number: message type} of the LEN fields that hold a message: the
# Scenario's (kraken.womd.encode) and tf.Example's (tensorflow/core/example/feature.proto).
_CHILDREN = {
    **MESSAGE_CHILDREN,
    "Example": {1: "Features"},
    "Features": {1: "FeatureEntry"},
    "FeatureEntry": {2: "Feature"},
    "Feature": {1: "BytesList", 2: "FloatList", 3: "Int64List"},
}
# Repeated scalar fields that may be packed: field number -> bytes per element (1: varints).
_PACKABLE = {
    "Scenario": {1: 8, 4: 1},
    "Lane": {9: 1, 10: 1},
    "StopSign": {1: 1},
    "FloatList": {1: 4},
    "Int64List": {1: 1},
}
# Singular fields (a second occurrence replaces the first, in the decoder as in protobuf).
_SINGULAR = {
    "Scenario": (5, 6, 10),
    "Track": (1, 2),
    "ObjectState": tuple(range(2, 12)),
    "MapFeature": (1,),
    "Lane": (1, 2, 3),
    "Line": (1,),
    "TrafficSignalLaneState": (1, 2, 3),
    "MapPoint": (1, 2, 3),
    "RequiredPrediction": (1, 2),
    "LaneNeighbor": (1, 2, 3, 4, 5),
    "BoundarySegment": (1, 2, 3, 4),
    "FeatureEntry": (1, 2),
}
# LEN fields that hold a string (or bytes), not a message.
_STRINGS = {"Scenario": (5,), "FeatureEntry": (1,), "BytesList": (1,)}

HUGE_LENGTHS = (2**31, 2**32 - 1, 2**32 + 7, 2**40, 2**63 - 1, 2**64 - 1)
EXTREME_VARINTS = (2**63 - 1, 2**64 - 1, -1, -(2**63), -(2**31) - 1, 2**31, 2**32)
PACKED_CLAIM = 2**31  # elements a mutated packed field claims
_ODD_DOUBLES = (float("nan"), float("inf"), -float("inf"), 1e300, -0.0, 1e7 + 1.0, 5e-324)
_ODD_FLOATS = (float("nan"), float("inf"), -float("inf"), 3.4e38, -0.0, 1e7 + 2.0, 1e-45)
# Inside a string: what file names, tar member names, JSON or UTF-8 may not take.
_ODD_STRINGS = (b".", b"/", b"\x00", b"\n", b"\xff\xfe", b"\xc3", b"..", b" ", b"\\", b"x" * 300)


@dataclasses.dataclass(frozen=True)
class _Field:
    """One field's place: its tag starts at `start`, its value spans [value_start, value_end)."""

    number: int
    wire_type: int
    start: int
    value_start: int
    value_end: int


@dataclasses.dataclass(frozen=True)
class _Message:
    """One message met on a walk: its type, its fields, and the LEN fields that enclose it."""

    type: str
    start: int
    end: int
    path: tuple[_Field, ...]
    fields: tuple[_Field, ...]


def _fields(data: bytes, start: int, end: int) -> tuple[_Field, ...] | None:
    """The fields of data[start:end], or None when it is not a well-formed message."""
    out = []
    pos = start
    try:
        while pos < end:
            number, wire_type, a, b, after = wire.next_field(data, pos, end)
            out.append(_Field(number, wire_type, pos, a, b))
            pos = after
    except (WireError, IndexError):
        return None
    return tuple(out)


def _chain(data: bytes, rng: np.random.Generator, numbers: tuple[int, ...] = ()) -> list[_Message]:
    """The messages on one random walk from the record down to a leaf message, outermost first.

    Args:
      numbers: field numbers to follow where the message has them (one per level), to reach a
        message of the same type as on another record's walk.
    """
    kind = "Example" if record_format(data) == "tf_example" else "Scenario"
    out = []
    start, end, path = 0, len(data), ()
    while True:
        fields = _fields(data, start, end)
        if fields is None:
            break
        out.append(_Message(kind, start, end, path, fields))
        children = [f for f in fields if f.wire_type == LEN and f.number in _CHILDREN.get(kind, {})]
        depth = len(path)
        if depth < len(numbers):
            same = [f for f in children if f.number == numbers[depth]]
            children = same or children
        if not children:
            break
        # A field number first, then one of its fields: a Scenario's tracks are met as often as
        # its (ten times more) map features.
        number = _pick(rng, sorted({f.number for f in children}))
        child = _pick(rng, [f for f in children if f.number == number])
        kind, start, end, path = _CHILDREN[kind][child.number], child.value_start, child.value_end, path + (child,)
    return out


def _tag_end(data: bytes, field: _Field) -> int:
    return wire.read_varint(data, field.start, field.value_start)[1]


def _replace(data: bytes, path: tuple[_Field, ...], a: int, b: int, new: bytes) -> bytes:
    """data with data[a:b] replaced by `new`, the length prefix of each field in `path` (the
    LEN fields around [a, b), outermost first) rewritten to the new payload size."""
    for field in reversed(path):
        payload = data[field.value_start : a] + new + data[b : field.value_end]
        new = data[field.start : _tag_end(data, field)] + wire.encode_varint(len(payload)) + payload
        a, b = field.start, field.value_end
    return data[:a] + new + data[b:]


def _pick(rng: np.random.Generator, items):
    return items[int(rng.integers(len(items)))]


def _pick_by_number(rng: np.random.Generator, items, number=lambda item: item.number):
    """A random item, its field number drawn first: a Scenario's one scenario_id is met as often
    as all its timestamps together."""
    chosen = _pick(rng, sorted({number(item) for item in items}))
    return _pick(rng, [item for item in items if number(item) == chosen])


def _pick_message(rng, chain: list[_Message], want: Callable[[_Message], list]):
    """A random (message, candidates) among the walk's messages that have candidates."""
    options = [(m, c) for m in chain if (c := want(m))]
    return _pick(rng, options) if options else (None, [])


def _changed(data: bytes, new: bytes | None, rng: np.random.Generator) -> bytes:
    """`new`, or a bit flip when the structural change found nothing to do or changed nothing."""
    return new if new is not None and new != data else bit_flip(data, rng)


# Content mutators ------------------------------------------------------------------------


def bit_flip(data: bytes, rng: np.random.Generator) -> bytes:
    """One to four random bits of the record flipped."""
    if not data:
        return b"\x80"
    out = bytearray(data)
    for bit in rng.choice(len(data) * 8, size=min(int(rng.integers(1, 5)), len(data) * 8), replace=False):
        out[bit // 8] ^= 1 << (bit % 8)
    return bytes(out)


def truncate(data: bytes, rng: np.random.Generator) -> bytes:
    """The record cut at a random point (possibly to nothing)."""
    return data[: int(rng.integers(0, len(data)))] if data else b"\x08"


def length_prefix(data: bytes, rng: np.random.Generator) -> bytes:
    """A LEN field's length rewritten to claim one of HUGE_LENGTHS (>= 2**31) bytes."""
    chain = _chain(data, rng)
    message, candidates = _pick_message(rng, chain, lambda m: [f for f in m.fields if f.wire_type == LEN])
    if message is None:
        return _changed(data, None, rng)
    field = _pick_by_number(rng, candidates)
    claim = int(_pick(rng, HUGE_LENGTHS))
    return _changed(
        data, _replace(data, message.path, _tag_end(data, field), field.value_start, wire.encode_varint(claim)), rng
    )


def _packed_fields(message: _Message) -> list[_Field]:
    numbers = _PACKABLE.get(message.type, {})
    return [f for f in message.fields if f.wire_type == LEN and f.number in numbers]


def _varint_spans(data: bytes, a: int, b: int) -> list[tuple[int, int]] | None:
    """The (start, end) of each varint of a packed run, or None when it is not one."""
    spans = []
    pos = a
    try:
        while pos < b:
            _, after = wire.read_varint(data, pos, b)
            spans.append((pos, after))
            pos = after
    except WireError:
        return None
    return spans


def varint_extreme(data: bytes, rng: np.random.Generator) -> bytes:
    """A varint (a field, or an element of a packed run) set to one of EXTREME_VARINTS
    (2**63 - 1, 2**64 - 1, negatives as 10 bytes, ...)."""

    def targets(m: _Message):
        out = [(m.path, f.value_start, f.value_end) for f in m.fields if f.wire_type == VARINT]
        for f in _packed_fields(m):
            if _PACKABLE[m.type][f.number] == 1:
                out += [(m.path + (f,), a, b) for a, b in _varint_spans(data, f.value_start, f.value_end) or ()]
        return out

    message, candidates = _pick_message(rng, _chain(data, rng), targets)
    if message is None:
        return _changed(data, None, rng)
    path, a, b = _pick(rng, candidates)
    return _changed(data, _replace(data, path, a, b, wire.encode_varint(int(_pick(rng, EXTREME_VARINTS)))), rng)


def packed_count(data: bytes, rng: np.random.Generator) -> bytes:
    """A packed repeated scalar field whose length claims PACKED_CLAIM (2**31) elements; where the
    walk meets none, one is added (a few real elements, then the claim runs past the end)."""
    chain = []
    for _ in range(4):  # a walk down a track meets no packed field; another walk may
        chain = _chain(data, rng)
        message, candidates = _pick_message(rng, chain, _packed_fields)
        if message is not None:
            field = _pick(rng, candidates)
            claim = PACKED_CLAIM * _PACKABLE[message.type][field.number]
            return _changed(
                data,
                _replace(data, message.path, _tag_end(data, field), field.value_start, wire.encode_varint(claim)),
                rng,
            )
    hosts = [m for m in chain if m.type in _PACKABLE]
    if not hosts:
        return _changed(data, None, rng)
    message = hosts[-1]
    number, width = _pick(rng, sorted(_PACKABLE[message.type].items()))
    elements = bytes(rng.integers(0, 0x80, 3 * width, dtype=np.uint8))
    new = wire.encode_varint((number << 3) | LEN) + wire.encode_varint(PACKED_CLAIM * width) + elements
    at = _pick(rng, [f.start for f in message.fields] + [message.end])
    return _changed(data, _replace(data, message.path, at, at, new), rng)


def splice(data: bytes, rng: np.random.Generator, donor: bytes) -> bytes:
    """A field of the donor record inserted into, or swapped for a field of, a message of the
    same type where the donor has one (else any donor field anywhere)."""
    chain = _chain(data, rng)
    if not chain:
        return _changed(data, None, rng)
    message = _pick(rng, chain)
    numbers = tuple(f.number for f in message.path)
    donor_chain = _chain(donor, rng, numbers)
    same = [m for m in donor_chain if m.type == message.type and m.fields]
    donors = same or [m for m in donor_chain if m.fields]
    if not donors:
        return _changed(data, None, rng)
    source = _pick(rng, donors)
    piece = _pick_by_number(rng, source.fields)
    piece_bytes = donor[piece.start : piece.value_end]
    if message.fields and rng.random() < 0.5:
        target = _pick_by_number(rng, message.fields)
        new = _replace(data, message.path, target.start, target.value_end, piece_bytes)
    else:
        at = _pick(rng, [f.start for f in message.fields] + [message.end])
        new = _replace(data, message.path, at, at, piece_bytes)
    return _changed(data, new, rng)


def _other_value(data: bytes, field: _Field, rng: np.random.Generator) -> bytes:
    """Another value for a scalar field (or an element of a packed run), in its wire type."""
    old = data[field.value_start : field.value_end]
    if field.wire_type == VARINT:
        value = wire.read_varint(data, field.value_start, field.value_end)[0]
        choice = _pick(rng, (value + 1, value - 1, 0, int(rng.integers(0, 2**31)), *EXTREME_VARINTS))
        return wire.encode_varint(int(choice))
    if field.wire_type == FIXED64:
        return struct.pack("<d", _pick(rng, (*_ODD_DOUBLES, float(rng.normal(0, 1e4)))))
    if field.wire_type == FIXED32:
        return struct.pack("<f", _pick(rng, (*_ODD_FLOATS, float(rng.normal(0, 100)))))
    # LEN: a string (scenario_id, a feature key): another of the same length, a cut of it, or
    # one of _ODD_STRINGS in its middle.
    choice = int(rng.integers(3))
    if choice == 0 and len(old):
        return bytes(rng.choice(np.frombuffer(b"0123456789abcdef", np.uint8), len(old)))
    if choice == 1:
        return old[: int(rng.integers(0, len(old) + 1))]
    middle = len(old) // 2
    return old[:middle] + _pick(rng, _ODD_STRINGS) + old[middle:]


def repeated_singular(data: bytes, rng: np.random.Generator) -> bytes:
    """A singular field (scenario_id, sdc_track_index, current_time_index, a track's id or
    object_type, a state's coordinate, ...) given a second time with another value, before or
    after the first; for a tf.Example, a feature map entry repeated with another feature's value
    (or a repeated key inside an entry)."""
    chain = _chain(data, rng)

    def singular(m: _Message):
        numbers = _SINGULAR.get(m.type, ())
        return [f for f in m.fields if f.number in numbers] if m.type != "Features" else list(m.fields)

    message, candidates = _pick_message(rng, chain, singular)
    if message is None:
        return _changed(data, None, rng)
    field = _pick_by_number(rng, candidates)
    if message.type == "Features":
        # The same key with the value of another entry (or of itself, cut short).
        other = _pick(rng, message.fields)
        entry = _fields(data, field.value_start, field.value_end) or ()
        other_parts = _fields(data, other.value_start, other.value_end) or ()
        key = [f for f in entry if f.number == 1]
        value = [f for f in other_parts if f.number == 2]
        if not key or not value:
            return _changed(data, None, rng)
        k, v = key[-1], value[-1]
        value_bytes = data[v.start : v.value_end]
        if other is field:
            value_bytes = value_bytes[: int(rng.integers(0, len(value_bytes)))]
        payload = data[k.start : k.value_end] + value_bytes
        duplicate = data[field.start : _tag_end(data, field)] + wire.encode_varint(len(payload)) + payload
    else:
        tag = data[field.start : _tag_end(data, field)]
        value = _other_value(data, field, rng)
        duplicate = tag + (wire.encode_varint(len(value)) if field.wire_type == LEN else b"") + value
    where = int(rng.integers(3))
    at = (field.value_end, field.start, message.end)[where]  # after it, before it, at the message's end
    return _changed(data, _replace(data, message.path, at, at, duplicate), rng)


def value_replace(data: bytes, rng: np.random.Generator) -> bytes:
    """A scalar's value replaced in place: a number by an odd one (NaN, inf, 1e300, -0.0, a
    coordinate just past the limit, an extreme varint), a string (scenario_id, a feature key or
    bytes value) by one holding '.', '/', NUL, invalid UTF-8 ..., or one element of a packed
    float, double or varint run; a number sometimes in every sibling message too (a column: the
    heading of every state of a track, say)."""

    def targets(m: _Message):
        out = [(m.path, f, 0) for f in m.fields if f.wire_type != LEN or f.number in _STRINGS.get(m.type, ())]
        return out + [(m.path + (f,), f, _PACKABLE[m.type][f.number]) for f in _packed_fields(m)]

    chain = _chain(data, rng)
    message, candidates = _pick_message(rng, chain, targets)
    if message is None:
        return _changed(data, None, rng)
    path, field, width = _pick_by_number(rng, candidates, lambda item: item[1].number)
    if field.wire_type != LEN and message.path and rng.random() < 0.3:
        return _changed(
            data,
            _column_replace(data, chain[chain.index(message) - 1], message, field, _other_value(data, field, rng)),
            rng,
        )
    if width == 1:  # an element of a packed varint run
        spans = _varint_spans(data, field.value_start, field.value_end)
        if not spans:
            return _changed(data, None, rng)
        a, b = _pick(rng, spans)
        field = _Field(0, VARINT, a, a, b)
    elif width:  # of a packed float or double run
        count = (field.value_end - field.value_start) // width
        if not count:
            return _changed(data, None, rng)
        a = field.value_start + width * int(rng.integers(count))
        field = _Field(0, FIXED32 if width == 4 else FIXED64, a, a, a + width)
    value = _other_value(data, field, rng)
    if field.wire_type == LEN:
        return _changed(
            data,
            _replace(data, path, _tag_end(data, field), field.value_end, wire.encode_varint(len(value)) + value),
            rng,
        )
    return _changed(data, _replace(data, path, field.value_start, field.value_end, value), rng)


def _column_replace(data: bytes, parent: _Message, message: _Message, field: _Field, value: bytes) -> bytes:
    """data with `field`'s number set to `value` in `message` and in every sibling of it (the
    parent's fields of the same number: say the heading of every state of a track)."""
    number = message.path[-1].number
    body = []
    for sibling in parent.fields:
        parts = _fields(data, sibling.value_start, sibling.value_end) if sibling.number == number else None
        if parts is None or sibling.wire_type != LEN:
            body.append(data[sibling.start : sibling.value_end])
            continue
        payload = b"".join(
            data[f.start : f.value_start] + value
            if f.number == field.number and f.wire_type == field.wire_type
            else data[f.start : f.value_end]
            for f in parts
        )
        body.append(data[sibling.start : _tag_end(data, sibling)] + wire.encode_varint(len(payload)) + payload)
    return _replace(data, parent.path, parent.start, parent.end, b"".join(body))


def field_drop(data: bytes, rng: np.random.Generator) -> bytes:
    """One random field of a random message on the walk removed."""
    message, candidates = _pick_message(rng, _chain(data, rng), lambda m: list(m.fields))
    if message is None:
        return _changed(data, None, rng)
    field = _pick_by_number(rng, candidates)
    return _changed(data, _replace(data, message.path, field.start, field.value_end, b""), rng)


def field_shuffle(data: bytes, rng: np.random.Generator) -> bytes:
    """The fields of a random message on the walk in a random order (a valid encoding of the
    same values, except that repeated fields change order)."""
    message, candidates = _pick_message(rng, _chain(data, rng), lambda m: list(m.fields) if len(m.fields) > 1 else [])
    if message is None:
        return _changed(data, None, rng)
    order = rng.permutation(len(candidates))
    body = b"".join(data[candidates[i].start : candidates[i].value_end] for i in order)
    return _changed(data, _replace(data, message.path, candidates[0].start, message.end, body), rng)


MUTATORS: dict[str, Callable[..., bytes]] = {
    "bit_flip": bit_flip,
    "truncate": truncate,
    "length_prefix": length_prefix,
    "varint_extreme": varint_extreme,
    "packed_count": packed_count,
    "splice": splice,
    "repeated_singular": repeated_singular,
    "value_replace": value_replace,
    "field_drop": field_drop,
    "field_shuffle": field_shuffle,
}
DONOR_MUTATORS = frozenset({"splice"})


# Framing mutators (a whole TFRecord file) ----------------------------------------------------

_HEADER = struct.Struct("<QI")


def _frames(data: bytes) -> list[tuple[int, int]]:
    """(offset, data length) of each complete record of a well-formed TFRecord file."""
    out = []
    pos = 0
    while pos + _HEADER.size <= len(data):
        length, _ = _HEADER.unpack_from(data, pos)
        if pos + _HEADER.size + length + 4 > len(data):
            break
        out.append((pos, length))
        pos += _HEADER.size + length + 4
    return out


def _framed(data: bytes, rng: np.random.Generator) -> tuple[int, int]:
    frames = _frames(data)
    if not frames:
        raise ValueError(f"data should be a TFRecord file of at least one record, got {len(data)} bytes")
    return _pick(rng, frames)


def frame_huge_length(data: bytes, rng: np.random.Generator) -> bytes:
    """A record's length set to one of HUGE_LENGTHS, with a valid length CRC."""
    offset, _ = _framed(data, rng)
    length = struct.pack("<Q", int(_pick(rng, HUGE_LENGTHS)))
    return data[:offset] + length + struct.pack("<I", masked_crc(length)) + data[offset + _HEADER.size :]


def frame_bad_length_crc(data: bytes, rng: np.random.Generator) -> bytes:
    """A bit of a record's length CRC flipped."""
    offset, _ = _framed(data, rng)
    out = bytearray(data)
    out[offset + 8 + int(rng.integers(4))] ^= 1 << int(rng.integers(8))
    return bytes(out)


def frame_bad_data_crc(data: bytes, rng: np.random.Generator) -> bytes:
    """A record's data CRC wrong: a bit of the CRC, or of the data it covers, flipped."""
    offset, length = _framed(data, rng)
    out = bytearray(data)
    if length and rng.random() < 0.5:
        out[offset + _HEADER.size + int(rng.integers(length))] ^= 1 << int(rng.integers(8))
    else:
        out[offset + _HEADER.size + length + int(rng.integers(4))] ^= 1 << int(rng.integers(8))
    return bytes(out)


def frame_cut(data: bytes, rng: np.random.Generator) -> bytes:
    """The file cut inside a record (its header, data or data CRC)."""
    offset, length = _framed(data, rng)
    return data[: offset + int(rng.integers(1, _HEADER.size + length + 4))]


FRAMING_MUTATORS: dict[str, Callable[[bytes, np.random.Generator], bytes]] = {
    "frame_huge_length": frame_huge_length,
    "frame_bad_length_crc": frame_bad_length_crc,
    "frame_bad_data_crc": frame_bad_data_crc,
    "frame_cut": frame_cut,
}


# Campaigns ------------------------------------------------------------------------------------


def mutate(name: str, data: bytes, rng: np.random.Generator, donor: bytes | None = None) -> bytes:
    """MUTATORS[name] applied to `data` (with `donor` for the mutators that take one)."""
    if name not in MUTATORS:
        raise ValueError(f"name should be one of {', '.join(MUTATORS)}, got {name!r}")
    if name in DONOR_MUTATORS:
        return MUTATORS[name](data, rng, data if donor is None else donor)
    return MUTATORS[name](data, rng)


def mutant_at(records: list[bytes], seed: int, index: int) -> tuple[str, int, bytes]:
    """Mutant `index` of a campaign: (mutator name, index of its source record, bytes).

    Mutators take turns (index modulo their number); the source and the donor (a record of the
    same format where there is another one) come from a generator seeded with (seed, index), so
    any one mutant can be made again without the ones before it.
    """
    names = list(MUTATORS)
    name = names[index % len(names)]
    rng = np.random.default_rng([seed, index])
    source = int(rng.integers(len(records)))
    fmt = record_format(records[source])
    peers = [i for i, r in enumerate(records) if i != source and record_format(r) == fmt]
    donor = records[_pick(rng, peers)] if peers else records[source]
    return name, source, mutate(name, records[source], rng, donor)


def mutants(records: Iterable[bytes], seed: int, count: int) -> Iterator[tuple[str, bytes]]:
    """Yields `count` (mutator name, mutated bytes) of the records, the same for the same seed."""
    records = list(records)
    if not records:
        raise ValueError("records should hold at least one record, got none")
    for index in range(count):
        name, _, data = mutant_at(records, seed, index)
        yield name, data
