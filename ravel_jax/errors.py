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


class SceneError(RavelError):
    """An environment scene or task specification is inconsistent (shape, size, slot count)."""


class TaskNotFoundError(RavelError, KeyError):
    """A task or split name is not in the environment registry."""


class DatasetError(RavelError):
    """A LeRobot dataset on disk is missing a file, a feature, or has inconsistent metadata."""


class WireFormatError(RavelError):
    """A websocket message is not openpi's msgpack-numpy, or holds a dtype the wire rejects."""


class RequestError(RavelError):
    """A decoded policy-server request is not an observation the policy can take."""
