"""The shard contract (docs/FORMAT.md): numpy, stdlib and zstandard only, no framework imports.

from kraken.format import encode_members, decode_members
members = encode_members(sample)          # {"meta.json": ..., "raster.ktb": ..., "agents.ktb": ...}
assert decode_members(members).scenario_id == sample.scenario_id
"""

from kraken.format.bundle import DTYPES, decode_bundle, encode_bundle
from kraken.format.members import MEMBER_SUFFIXES, check_key, decode_members, decode_meta, encode_members, wds_decoder
from kraken.format.sample import (
    CONTRACT_VERSION,
    CURRENT_FIELDS,
    FUTURE_FIELDS,
    HISTORY_FIELDS,
    RasterGeometry,
    Sample,
    SparseRaster,
    future_in_agent_frame,
)

__all__ = [
    "CONTRACT_VERSION",
    "CURRENT_FIELDS",
    "DTYPES",
    "FUTURE_FIELDS",
    "HISTORY_FIELDS",
    "MEMBER_SUFFIXES",
    "RasterGeometry",
    "Sample",
    "SparseRaster",
    "check_key",
    "decode_bundle",
    "decode_members",
    "decode_meta",
    "encode_bundle",
    "encode_members",
    "future_in_agent_frame",
    "wds_decoder",
]
