"""openpi-compatible policy serving: the msgpack-numpy wire format, the websocket server, and
the synchronous and rolling sessions behind it (`policy_server`)."""

from ravel_jax.serving.server import PolicyServer
from ravel_jax.serving.sessions import RollingSession, SyncSession, policy_server

__all__ = ["PolicyServer", "RollingSession", "SyncSession", "policy_server"]
