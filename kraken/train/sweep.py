"""A covariance-scale sweep's pure parts: the per-type pick and the tuned config text (`kraken sweep-sigma` runs it)."""

from __future__ import annotations

import re

__all__ = ["TYPES", "FIELD", "pick", "write_config"]

TYPES = ("TYPE_VEHICLE", "TYPE_PEDESTRIAN", "TYPE_CYCLIST")
FIELD = {"waymo": "sigma", "constant": "constant_std"}


def pick(scores: dict[float, dict[str, float]]) -> dict[str, float]:
    """Per type, the value with the highest mAP (ties: the smaller value); types never scored keep None."""
    best = {}
    for t in TYPES:
        seen = [(v, s[t]) for v, s in sorted(scores.items()) if s.get(t) is not None]
        best[t] = max(seen, key=lambda vs: (vs[1], -vs[0]))[0] if seen else None
    return best


def write_config(base_text: str, mode: str, values: tuple[float, float, float], note: str) -> str:
    """The base TOML with [model.loss.covariance] mode and the swept field set (other lines kept)."""
    field = FIELD[mode]
    line = f"{field} = [{', '.join(repr(float(v)) for v in values)}]"
    header = "[model.loss.covariance]"
    if header not in base_text:
        base_text = base_text.rstrip("\n") + f"\n\n{header}\n"
    head, _, tail = base_text.partition(header)
    # The covariance table runs to the next table header (or the end).
    m = re.search(r"^\[", tail, re.M)
    table, rest = (tail[: m.start()], tail[m.start() :]) if m else (tail, "")
    # Drop the lines being replaced together with the comment lines right above them.
    table = re.sub(rf"(?:^#.*\n)*^(mode|{field}) = .*\n?", "", table, flags=re.M)
    table = f'\n# {note}\nmode = "{mode}"\n{line}\n' + table.lstrip("\n")
    return head + header + table + rest
