"""`ravel.json`: what an exported RAVEL checkpoint's weights do not say about how it was trained.

openpi keeps the action horizon, the prompt length and format in its training config, not in
the checkpoint, and the weights cannot say whether the model predicts relative actions (paper
appendix A) or how its chunk was split into slots. Serving a model with any of these different
from training gives wrong actions without an error, so RAVEL's exports record them:

    {"action_horizon": 10, "max_token_len": 200, "discrete_state_input": false,
     "actions_per_slot": 1, "relative_dims": [true, true, false]}

`relative_dims` is null for a model of absolute actions. An openpi checkpoint has no such file;
`load_policy` then takes its arguments or openpi's defaults.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

from ravel_jax.errors import CheckpointError

TRAINING_RECORD_FILENAME = "ravel.json"


@dataclasses.dataclass(frozen=True)
class TrainingRecord:
    """action_horizon: H. max_token_len: the prompt's token budget. discrete_state_input:
    whether pi0.5's prompt carried the discretised state. actions_per_slot: h of the rolling
    objective (K = H / h slots). relative_dims: per action dim, True where the model predicts
    actions relative to the normalised state; None for absolute actions."""

    action_horizon: int
    max_token_len: int
    discrete_state_input: bool
    actions_per_slot: int = 1
    relative_dims: tuple[bool, ...] | None = None

    def to_json(self) -> dict:
        record = dataclasses.asdict(self)
        if self.relative_dims is not None:
            record["relative_dims"] = list(self.relative_dims)
        return record


_TYPES = {
    "action_horizon": int,
    "max_token_len": int,
    "discrete_state_input": bool,
    "actions_per_slot": int,
}


def parse_training_record(record, source: str) -> TrainingRecord:
    """A TrainingRecord from a decoded JSON object; errors name `source` and the key."""
    if not isinstance(record, dict):
        raise CheckpointError(f"{source}: expected a JSON object, found {type(record).__name__}")
    known = {field.name for field in dataclasses.fields(TrainingRecord)}
    unknown = sorted(set(record) - known)
    if unknown:
        raise CheckpointError(f"{source}: unknown keys {unknown}; known: {sorted(known)}")
    missing = sorted(key for key in ("action_horizon", "max_token_len", "discrete_state_input")
                     if key not in record)
    if missing:
        raise CheckpointError(f"{source}: missing keys {missing}")
    for key, kind in _TYPES.items():
        value = record.get(key, 1)
        # bool is an int in Python; neither may stand for the other here.
        if type(value) is not kind:
            raise CheckpointError(f"{source}: {key} must be {kind.__name__}, found {value!r}")
        if kind is int and value < 1:
            raise CheckpointError(f"{source}: {key} must be >= 1, found {value}")
    dims = record.get("relative_dims")
    if dims is not None:
        if not isinstance(dims, list) or not all(type(d) is bool for d in dims):
            raise CheckpointError(f"{source}: relative_dims must be null or a list of booleans")
        dims = tuple(dims)
    parsed = TrainingRecord(
        action_horizon=record["action_horizon"],
        max_token_len=record["max_token_len"],
        discrete_state_input=record["discrete_state_input"],
        actions_per_slot=record.get("actions_per_slot", 1),
        relative_dims=dims,
    )
    if parsed.action_horizon % parsed.actions_per_slot:
        raise CheckpointError(
            f"{source}: actions_per_slot {parsed.actions_per_slot} does not divide "
            f"action_horizon {parsed.action_horizon}"
        )
    return parsed


def training_record_path(ckpt_dir) -> pathlib.Path:
    """Where a checkpoint keeps its record: `<ckpt_dir>/ravel.json`."""
    return pathlib.Path(ckpt_dir) / TRAINING_RECORD_FILENAME


def reconcile(record: TrainingRecord, source, **given) -> dict:
    """{key: the record's value} for each keyword, where `given` (None: not given) agrees with
    the record; a contradiction is an error naming `source` and the key."""
    values = {}
    for key, value in given.items():
        recorded = getattr(record, key)
        if value is not None and value != recorded:
            raise CheckpointError(
                f"{key}={value!r} contradicts {source}, which records {recorded!r}: the model "
                f"was trained with that; leave {key} out"
            )
        values[key] = recorded
    return values


def read_training_record(ckpt_dir) -> TrainingRecord | None:
    """`<ckpt_dir>/ravel.json` parsed, or None where the checkpoint has none (openpi's)."""
    path = training_record_path(ckpt_dir)
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise CheckpointError(f"{path}: unreadable ({error})") from error
    return parse_training_record(record, str(path))


def write_training_record(ckpt_dir, record: TrainingRecord) -> pathlib.Path:
    """Writes `<ckpt_dir>/ravel.json` (the directory must exist) and returns its path."""
    path = training_record_path(ckpt_dir)
    path.write_text(json.dumps(record.to_json(), indent=2) + "\n")
    return path
