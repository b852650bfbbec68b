"""Reading the TOML files users write (training and featurizer configs)."""

from __future__ import annotations

import tomllib
from pathlib import Path

from kraken.errors import UserError

__all__ = ["read_toml"]


def read_toml(path: str | Path, what: str) -> dict:
    """The top-level table of a TOML file.

    Raises:
      FileNotFoundError: no file at `path` (`what` names the kind of file in the message).
      UserError: the file is not valid TOML, naming it.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} should be a TOML file, got {str(path)!r} (not found)")
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as err:
        raise UserError(f"{path}: not valid TOML: {err}") from None
