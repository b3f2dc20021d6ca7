"""Errors raised on bad input. Each message names the offending key, path, shape or file."""


class RavelError(Exception):
    """Base class of the errors ravel-jax raises on bad input."""


class CheckpointError(RavelError):
    """A checkpoint directory or file is missing, unreadable, or of the wrong kind."""


class CheckpointMismatchError(CheckpointError):
    """A stored parameter tree does not match the model: a path or a shape differs."""


class NormStatsError(RavelError):
    """norm_stats.json is missing, malformed, or lacks a key that is needed."""


class ObservationError(RavelError):
    """An observation lacks a camera, state or prompt, or one of them has the wrong shape."""


class TokenizerError(RavelError):
    """The SentencePiece model file is missing or cannot be loaded."""
