"""The sharded train step (ravel_jax/training/sharding.py): on 8 simulated CPU devices, a
(data 2, fsdp 4) mesh gives the same losses and parameters as one device.

The 8 devices exist only in a subprocess (XLA_FLAGS must be set before jax initialises), so
the other tests keep one device.
"""

import json
import os
import subprocess
import sys

import numpy as np
from jax.sharding import PartitionSpec

from ravel_jax.training.sharding import fsdp_spec

WORKER = r"""
import dataclasses, json
import jax, jax.numpy as jnp, numpy as np
from flax import traverse_util
from ravel_jax.config import fixture_config
from ravel_jax.policy import bundled_checkpoint
from ravel_jax.training.checkpoint import initial_params
from ravel_jax.observation import Observation
from ravel_jax.training import sharding
from ravel_jax.training.objective import ObjectiveConfig, StreamingBatch
from ravel_jax.training.optimizer import OptimizerConfig, lr_schedule, make_optimizer
from ravel_jax.training.state import ModelBinder, init_train_state
from ravel_jax.training.step import jit_train_step, make_train_step

assert jax.device_count() == 8, jax.devices()
config = fixture_config(offset_conditioning=True, dtype="float32", image_keys=("base_0_rgb",))
params = jax.device_get(initial_params(config, bundled_checkpoint()))
# A large Adam eps keeps the update a smooth function of the gradient: with eps 1e-8 a leaf
# whose gradient is ~1e-8 moves by +-lr on the last bit of a reduction's rounding order.
opt_config = OptimizerConfig(peak_lr=1e-3, warmup_steps=1, decay_steps=10, eps=1e-3)
optimizer = make_optimizer(opt_config)
keys = jax.random.split(jax.random.key(1), 3)
obs = Observation.zeros(config, 8)
obs = dataclasses.replace(
    obs,
    images={k: np.asarray(jax.random.uniform(keys[0], v.shape, minval=-1, maxval=1)) for k, v in obs.images.items()},
    state=np.asarray(jax.random.normal(keys[1], (8, 32))),
)
batch = jax.device_get(StreamingBatch(
    obs=obs,
    actions=jax.random.normal(keys[2], (8, 2, 10, 32)),
    action_mask=jnp.ones((8, 2, 10), bool).at[0, 1, 4:].set(False),
    offsets=jnp.tile(jnp.asarray([[0, 3]], jnp.int32), (8, 1)),
))
train_step = make_train_step(ModelBinder(config), ObjectiveConfig(5, 2), optimizer, lr_schedule(opt_config), 0.99)
init = lambda p: init_train_state(p, optimizer, ema=True, frozen_dtype=jnp.float32)
results = {}
for name, mesh in {"one": sharding.make_mesh(1, jax.devices()[:1]), "eight": sharding.make_mesh(4)}.items():
    abstract = jax.eval_shape(init, params)
    shardings = sharding.state_shardings(abstract, mesh, min_bytes=0)
    state = jax.jit(init, out_shardings=shardings)(params)
    step = jit_train_step(train_step, shardings, sharding.batch_shardings(batch, mesh), sharding.replicated(mesh))
    losses = []
    for _ in range(2):
        state, metrics = step(state, sharding.put_batch(batch, mesh))
        losses.append(float(metrics["loss"]))
        losses.append(float(metrics["grad_norm"]))
    kernel = state.trained["PaliGemma"]["llm"]["layers"]["mlp_1"]["gating_einsum"]
    results[name] = {
        "losses": losses,
        "trained": {k: np.asarray(v).tolist() for k, v in traverse_util.flatten_dict(jax.device_get(state.trained), sep="/").items()},
        "mu_spec": str(jax.tree.leaves(state.opt_state)[1].sharding.spec),
        "kernel_spec": str(kernel.sharding.spec),
        "kernel_shard": list(kernel.addressable_shards[0].data.shape),
        "mesh": dict(mesh.shape),
    }
print("RESULT " + json.dumps(results))
"""


def test_fsdp_spec_follows_openpi():
    mib = 2**20
    assert fsdp_spec((1024, 4096), 4, 1) == PartitionSpec()  # fsdp of 1
    assert fsdp_spec((4096,), 4, 4) == PartitionSpec()  # 1-D
    assert fsdp_spec((16, 64), 4, 4) == PartitionSpec()  # < 4 MiB
    assert fsdp_spec((1024, 4096), 4, 4) == PartitionSpec(None, "fsdp")  # largest axis
    assert fsdp_spec((4098, 1024), 4, 4) == PartitionSpec(None, "fsdp")  # largest not divisible
    assert fsdp_spec((1023, 1025), 4, 4, min_bytes=mib) == PartitionSpec()  # none divides


def test_eight_device_step_equals_one_device_step():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=8", JAX_PLATFORMS="cpu")
    proc = subprocess.run(
        [sys.executable, "-c", WORKER], env=env, capture_output=True, text=True, timeout=400
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    line = next(l for l in proc.stdout.splitlines() if l.startswith("RESULT "))
    results = json.loads(line[len("RESULT ") :])
    one, eight = results["one"], results["eight"]
    assert eight["mesh"] == {"data": 2, "fsdp": 4} and one["mesh"] == {"data": 1, "fsdp": 1}
    # The big expert kernel [4, 2, 64, 128] really is split 4 ways over fsdp on its largest axis.
    assert "fsdp" in eight["kernel_spec"] and eight["kernel_shard"] == [4, 2, 64, 32]
    assert one["kernel_shard"] == [4, 2, 64, 128]
    # [loss, grad_norm] of steps 1 and 2.
    np.testing.assert_allclose(eight["losses"], one["losses"], rtol=1e-5)
    assert one["losses"][2] != one["losses"][0] and one["losses"][1] > 0
    for path, value in one["trained"].items():
        np.testing.assert_allclose(np.asarray(eight["trained"][path]), np.asarray(value), atol=1e-6, rtol=1e-5, err_msg=path)
