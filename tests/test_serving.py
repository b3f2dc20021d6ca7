"""The policy server against openpi's own client (`openpi-client` from PyPI) on loopback.

openpi-client 0.1.2 pins numpy < 2, which no install of this project can satisfy (jax needs
numpy >= 2), so it cannot be a dependency in pyproject.toml. It only imports numpy, msgpack and
websockets (all ours), so `openpi_client_module` installs it with --no-deps when it is missing.
"""

import importlib
import logging
import subprocess
import sys
import threading
import time
import urllib.request

import msgpack
import numpy as np
import pytest
import websockets
from websockets.sync.client import connect

from ravel_jax.policy import load_policy
from ravel_jax.runtime import RuntimeConfig
from ravel_jax.serving import PolicyServer, policy_server
from ravel_jax.serving.msgpack_numpy import packb, unpackb

OPENPI_CLIENT = "openpi-client==0.1.2"
MAX_REQUEST_BYTES = 1 << 20
WAIT_S = 30.0


@pytest.fixture(scope="module")
def openpi_client():
    try:
        return importlib.import_module("openpi_client.websocket_client_policy")
    except ImportError:
        subprocess.run(
            [sys.executable, "-m", "pip", "install", "-q", "--no-deps", OPENPI_CLIENT],
            check=True, timeout=120,
        )
        return importlib.import_module("openpi_client.websocket_client_policy")


@pytest.fixture(scope="module")
def policy():
    return load_policy(dtype="float32")


@pytest.fixture(scope="module")
def sync_server(policy):
    server = policy_server(policy, "sync", max_request_bytes=MAX_REQUEST_BYTES).start()
    yield server
    server.close()


@pytest.fixture(scope="module")
def rolling_server(policy):
    config = RuntimeConfig(control_hz=30.0, design="threads")
    server = policy_server(
        policy, "rolling", runtime_config=config, layout="serving", modulation="table",
        max_request_bytes=MAX_REQUEST_BYTES,
    )
    yield server.start()
    server.close()


def raw_observation(policy, seed=0):
    rng = np.random.default_rng(seed)
    return {
        "image": {
            key: rng.integers(0, 256, (224, 224, 3), dtype=np.uint8)
            for key in policy.model.config.image_keys
        },
        "state": rng.uniform(-1, 1, 8),
        "prompt": "pick up the red cube",
    }


def context_workers():
    return [t for t in threading.enumerate() if t.name.startswith("ravel-context-worker")]


def wait_until(predicate):
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


def test_healthz(sync_server):
    with urllib.request.urlopen(f"http://127.0.0.1:{sync_server.port}/healthz", timeout=WAIT_S) as reply:
        assert reply.status == 200 and reply.read() == b"OK\n"


def test_sync_mode_returns_chunks(openpi_client, policy, sync_server):
    client = openpi_client.WebsocketClientPolicy("127.0.0.1", sync_server.port)
    metadata = client.get_server_metadata()
    assert metadata["mode"] == "sync" and metadata["action_horizon"] == 10
    assert metadata["actions_per_reply"] == 10 and metadata["asset_id"] == "fixture_droid_like"
    replies = [client.infer(raw_observation(policy)) for _ in range(2)]
    client._ws.close()
    for reply in replies:
        assert reply["actions"].shape == (10, 8) and reply["actions"].dtype == np.float64
        assert np.all(np.isfinite(reply["actions"]))
        assert reply["policy_timing"]["infer_ms"] > 0
    assert "prev_total_ms" not in replies[0]["server_timing"]
    assert replies[1]["server_timing"]["prev_total_ms"] >= replies[0]["server_timing"]["infer_ms"]
    # Fresh noise per request, as openpi: two chunks of one observation differ.
    assert not np.allclose(replies[0]["actions"], replies[1]["actions"])


def test_rolling_mode_returns_one_slot_per_step(openpi_client, policy, rolling_server):
    client = openpi_client.WebsocketClientPolicy("127.0.0.1", rolling_server.port)
    metadata = client.get_server_metadata()
    assert metadata["mode"] == "rolling" and metadata["design"] == "threads" and metadata["attention"] == "xla"
    assert metadata["actions_per_reply"] == 1 and metadata["num_slots"] == 10
    assert metadata["layout"] == "serving" and metadata["balance"] == "flops"
    assert metadata["modulation"] == "table"
    assert metadata["prefill_gemms"] == "cublas"  # the serving layout's default on the CPU
    assert metadata["prefill_attention"] == "xla"
    replies = [client.infer(raw_observation(policy, seed)) for seed in range(4)]
    assert len(context_workers()) >= 1
    client._ws.close()
    actions = np.stack([reply["actions"] for reply in replies])
    assert actions.shape == (4, 1, 8) and np.all(np.isfinite(actions))
    assert all(not np.allclose(actions[i], actions[i + 1]) for i in range(3))
    for reply in replies:
        timing = reply["policy_timing"]
        assert isinstance(timing["offset"], int) and timing["offset"] >= 0
        assert timing["held"] is False
        # The action's source observation is at least as old as this request's handling.
        assert timing["observation_age_ms"] >= timing["infer_ms"] - 1.0
    assert wait_until(lambda: rolling_server.active_sessions == 0 and not context_workers())


def test_malformed_requests_get_errors_and_the_server_keeps_serving(openpi_client, policy, rolling_server, caplog):
    caplog.set_level(logging.WARNING, logger="ravel_jax.serving")
    client = openpi_client.WebsocketClientPolicy("127.0.0.1", rolling_server.port)
    good = raw_observation(policy)
    cases = {
        "missing keys": ({"image": good["image"], "prompt": "x"}, "no 'state'"),
        "state dtype": ({**good, "state": np.array(["a", "b"])}, "state: expected a numeric array"),
        "image dtype": (
            {**good, "image": {**good["image"], "base_0_rgb": np.zeros((224, 224, 3), np.int32)}},
            "expected uint8 or float",
        ),
        "state shape": ({**good, "state": np.zeros((2, 8))}, "state: expected a vector"),
        "image shape": (
            {**good, "image": {**good["image"], "base_0_rgb": np.zeros((224, 224), np.uint8)}},
            "expected [H, W, 3]",
        ),
    }
    for name, (request, message) in cases.items():
        with pytest.raises(RuntimeError, match="bad request") as error:
            client.infer(request)
        assert message in str(error.value), name
    ws = client._ws
    for frame, message in [
        (b"\xc1 garbage bytes", "not a msgpack message"),
        (packb([1, 2, 3]), "a request must be a map"),
        (
            msgpack.packb({"state": {b"__ndarray__": True, b"data": bytes(8), b"dtype": "<c8", b"shape": [1]}}),
            "unsupported dtype <c8 (complex)",
        ),
        (
            msgpack.packb({"state": {b"__ndarray__": True, b"data": bytes(3), b"dtype": "<f4", b"shape": [2]}}),
            "needs 8 bytes, found 3",
        ),
    ]:
        ws.send(frame)
        reply = ws.recv(timeout=WAIT_S)
        assert isinstance(reply, str) and reply.startswith("bad request") and message in reply
    # The same connection still serves a good request.
    assert client.infer(good)["actions"].shape == (1, 8)
    ws.close()
    assert sum("bad request" in r.message for r in caplog.records) == len(cases) + 4

    oversized = openpi_client.WebsocketClientPolicy("127.0.0.1", rolling_server.port)
    with pytest.raises(websockets.ConnectionClosed) as closed:
        oversized.infer({**good, "padding": np.zeros(2 * MAX_REQUEST_BYTES, np.uint8)})
    assert closed.value.rcvd.code == 1009  # message too big
    next_client = openpi_client.WebsocketClientPolicy("127.0.0.1", rolling_server.port)
    assert next_client.infer(good)["actions"].shape == (1, 8)
    next_client._ws.close()
    assert wait_until(lambda: rolling_server.active_sessions == 0 and not context_workers())


class FailingSession:
    def infer(self, request, received_at):
        raise ZeroDivisionError("injected")

    def close(self):
        pass


class EchoSession:
    def infer(self, request, received_at):
        return {"actions": np.asarray(request["state"]) * 2}

    def close(self):
        pass


def test_internal_error_closes_only_that_connection():
    sessions = iter([FailingSession(), EchoSession()])
    before = set(threading.enumerate())
    server = PolicyServer(lambda: next(sessions), {"mode": "test"}).start()
    # No client keepalive thread (websockets starts one a connection and it ends a moment after
    # the close), so that the threads compared at the end are the server's.
    quiet = dict(ping_interval=None)
    try:
        with connect(f"ws://127.0.0.1:{server.port}", **quiet) as ws:
            assert unpackb(ws.recv(timeout=WAIT_S)) == {"mode": "test"}
            ws.send(packb({"state": np.ones(2)}))
            reply = ws.recv(timeout=WAIT_S)
            assert reply.startswith("internal error") and "ZeroDivisionError: injected" in reply
            with pytest.raises(websockets.ConnectionClosed) as closed:
                ws.recv(timeout=WAIT_S)
            assert closed.value.rcvd.code == 1011
        with connect(f"ws://127.0.0.1:{server.port}", **quiet) as ws:
            ws.recv(timeout=WAIT_S)
            ws.send(packb({"state": np.arange(3.0)}))
            np.testing.assert_array_equal(unpackb(ws.recv(timeout=WAIT_S))["actions"], [0.0, 2.0, 4.0])
    finally:
        server.close()
    assert set(threading.enumerate()) <= before


def test_codec_round_trips_openpi_encoding(openpi_client):
    from openpi_client import msgpack_numpy as openpi_codec

    tree = {
        "a": np.arange(12, dtype=np.float32).reshape(3, 4)[:, ::2],
        "b": np.array([True, False]),
        "c": np.uint8(7),
        "d": [np.int64(-3), "text", 1.5],
    }
    for decoded in (unpackb(openpi_codec.packb(tree)), openpi_codec.unpackb(packb(tree))):
        np.testing.assert_array_equal(decoded["a"], tree["a"])
        assert decoded["a"].dtype == np.float32 and decoded["b"].dtype == np.bool_
        assert decoded["c"] == 7 and decoded["c"].dtype == np.uint8
        assert decoded["d"][0] == -3 and decoded["d"][1:] == ["text", 1.5]
    with pytest.raises(Exception, match="complex"):
        packb({"z": np.zeros(2, np.complex64)})


def test_serve_cli_offers_every_attention_the_policy_takes(capsys):
    """ravel-serve's --attention choices are the library's, so none is offered that the policy
    would refuse and none the policy takes is hidden."""
    from eval.serve import main
    from ravel_jax.models.serving import ATTENTION_IMPLEMENTATIONS

    with pytest.raises(SystemExit):
        main(["--attention", "flash"])
    message = capsys.readouterr().err
    offered = message.split("choose from ")[1].split(")")[0].replace("'", "").split(", ")
    assert tuple(offered) == ATTENTION_IMPLEMENTATIONS
