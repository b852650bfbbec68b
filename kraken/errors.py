"""Domain errors of the Kraken toolkit; each subclasses a built-in so callers can catch broadly."""

from __future__ import annotations

__all__ = ["UserError", "RecordError", "FormatError", "ShardError", "USER_ERRORS"]


class RecordError(ValueError):
    """A WOMD record that cannot be read or is not a usable Scenario.

    The message names where (file and record index), what (the field) and why. `kind` is a short
    stable code for counters and dead-letter outputs: one of "truncated", "bad_crc",
    "unreadable", "not_a_scenario", "missing_field", "out_of_range", "non_finite", "empty",
    "wrong_shape" (a tf.Example feature of the wrong length or list type), "mixed_formats" (a
    record whose format, Scenario or tf.Example, is not its file's),
    "split_mismatch" (a record whose shape is another split's), "duplicate" (a scenario id seen
    before in the run's input), "unexpected" (an error the decoder or featurizer did not
    anticipate: a bug to report, caught so that one record cannot stop a run).

    Attributes:
      kind: the stable reason code.
      reason: human-readable explanation.
      path: the source file, when known.
      record: the record's index in its file, when known.
      field: the offending field path (e.g. "tracks[3].states[12].center_x"), when known.
      scenario_id: the scenario id, when it could be read.
    """

    KINDS = (
        "truncated",
        "bad_crc",
        "unreadable",
        "not_a_scenario",
        "missing_field",
        "out_of_range",
        "non_finite",
        "empty",
        "wrong_shape",
        "mixed_formats",
        "split_mismatch",
        "duplicate",
        "unexpected",
    )

    def __init__(
        self,
        kind: str,
        reason: str,
        *,
        path: str | None = None,
        record: int | None = None,
        field: str | None = None,
        scenario_id: str | None = None,
    ):
        if kind not in self.KINDS:
            raise ValueError(f"kind should be one of {self.KINDS}, got {kind!r}")
        self.kind = kind
        self.reason = reason
        self.path = path
        self.record = record
        self.field = field
        self.scenario_id = scenario_id
        super().__init__(self._message())

    def _message(self) -> str:
        where = []
        if self.path is not None:
            where.append(str(self.path))
        if self.record is not None:
            where.append(f"record {self.record}")
        if self.scenario_id:
            where.append(f"scenario {self.scenario_id}")
        if self.field:
            where.append(f"field {self.field}")
        prefix = ": ".join(where)
        return f"{prefix}: {self.reason} [{self.kind}]" if prefix else f"{self.reason} [{self.kind}]"

    def located(self, *, path: str | None = None, record: int | None = None) -> RecordError:
        """Returns a copy that also names the file and record (used where they become known)."""
        return RecordError(
            self.kind,
            self.reason,
            path=self.path if path is None else path,
            record=self.record if record is None else record,
            field=self.field,
            scenario_id=self.scenario_id,
        )

    def __reduce__(self):
        # Beam ships exceptions between workers by pickling; keep the keyword fields.
        return (_rebuild, (self.kind, self.reason, self.path, self.record, self.field, self.scenario_id))


def _rebuild(kind, reason, path, record, field, scenario_id) -> RecordError:
    return RecordError(kind, reason, path=path, record=record, field=field, scenario_id=scenario_id)


class FormatError(ValueError):
    """Shard data that does not follow the sample contract (docs/FORMAT.md): an unknown contract
    version, a member or array that is missing, or one of the wrong dtype or shape.

    The message names the shard or sample and the member or field.
    """


class ShardError(FormatError):
    """A shard that cannot be used: missing, truncated, of an unknown contract version, holding a
    pickle member, or with samples that break the contract.

    Attributes:
      url: the shard.
      kind: a stable code: "missing", "unreadable", "truncated", "version", "pickle",
        "incomplete" (a sample lacks members, or fewer samples than the manifest says), "sample"
        (one sample failed to decode).
      key: the sample key, when one sample is at fault.
    """

    KINDS = ("missing", "unreadable", "truncated", "version", "pickle", "incomplete", "sample")

    def __init__(self, url: str, kind: str, reason: str, key: str | None = None):
        if kind not in self.KINDS:
            raise ValueError(f"kind should be one of {self.KINDS}, got {kind!r}")
        self.url, self.kind, self.reason, self.key = url, kind, reason, key
        where = f"{url}: sample {key}" if key else url
        super().__init__(f"{where}: {reason} [{kind}]")

    def __reduce__(self):
        # DataLoader workers send exceptions to the main process by pickling.
        return (ShardError, (self.url, self.kind, self.reason, self.key))


class UserError(ValueError):
    """A bad argument, setting or input file given by the user (not a bug of ours).

    The message names the argument or file, what was expected and what was received. The CLI
    prints it (and RecordError, FormatError) as one line without a traceback; any other
    exception keeps its traceback.
    """


# What the CLI reports as one line: our user-facing errors, and files that are not there or
# combinations we do not support (both raised for the user's arguments).
USER_ERRORS = (UserError, RecordError, FormatError, FileNotFoundError, NotImplementedError)
