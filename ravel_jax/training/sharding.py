"""Device placement: a ("data", "fsdp") mesh and NamedShardings for train state and batches.

One code path serves one device, many devices and many hosts. The mesh is
(devices / fsdp_devices, fsdp_devices) over every device of every process; batches are split
along their leading axis over both mesh axes; train-state arrays are placed as openpi's
`fsdp_sharding`: replicated when fsdp is 1, when the array has fewer than 2 dims or is smaller
than `min_bytes` (4 MiB), otherwise sharded over "fsdp" along its largest axis divisible by the
fsdp size (replicated when none divides). Each process passes only its local part of a batch
(`put_batch`); with several processes call `initialize_distributed` first.
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

DATA_AXES = ("data", "fsdp")
MIN_SHARD_BYTES = 4 * 2**20


def initialize_distributed() -> None:
    """Joins the multi-host job when the launcher says there is one (JAX_COORDINATOR_ADDRESS,
    or a cluster jax.distributed detects: SLURM, Open MPI, Cloud TPU); a single process does
    nothing."""
    if jax.distributed.is_initialized():
        return
    if os.environ.get("JAX_COORDINATOR_ADDRESS"):
        jax.distributed.initialize(
            coordinator_address=os.environ["JAX_COORDINATOR_ADDRESS"],
            num_processes=int(os.environ["JAX_NUM_PROCESSES"]),
            process_id=int(os.environ["JAX_PROCESS_ID"]),
        )
    elif any(key in os.environ for key in ("SLURM_JOB_ID", "OMPI_COMM_WORLD_SIZE")):
        jax.distributed.initialize()


def make_mesh(fsdp_devices: int = 1, devices=None) -> Mesh:
    """The (data, fsdp) mesh over `devices` (default: all devices of all processes)."""
    devices = jax.devices() if devices is None else list(devices)
    if fsdp_devices < 1 or len(devices) % fsdp_devices:
        raise ValueError(
            f"fsdp_devices={fsdp_devices} must be >= 1 and divide the {len(devices)} devices"
        )
    grid = np.asarray(devices, dtype=object).reshape(len(devices) // fsdp_devices, fsdp_devices)
    return Mesh(grid, DATA_AXES)


def fsdp_spec(shape, itemsize: int, fsdp_size: int, min_bytes: int = MIN_SHARD_BYTES):
    """PartitionSpec of one train-state array by openpi's rules (see the module docstring)."""
    if fsdp_size == 1 or len(shape) < 2 or int(np.prod(shape)) * itemsize < min_bytes:
        return PartitionSpec()
    for axis in sorted(range(len(shape)), key=lambda i: shape[i], reverse=True):
        if shape[axis] % fsdp_size == 0:
            spec = [None] * len(shape)
            spec[axis] = "fsdp"
            return PartitionSpec(*spec)
    return PartitionSpec()


def state_shardings(abstract_tree, mesh: Mesh, min_bytes: int = MIN_SHARD_BYTES):
    """NamedSharding for every leaf of a (shape-only) train-state tree."""
    fsdp = mesh.shape["fsdp"]

    def place(leaf):
        spec = fsdp_spec(leaf.shape, np.dtype(leaf.dtype).itemsize, fsdp, min_bytes)
        return NamedSharding(mesh, spec)

    return jax.tree.map(place, abstract_tree)


def batch_shardings(batch_tree, mesh: Mesh):
    """Every batch leaf split along its leading (batch) axis over both mesh axes."""
    sharding = NamedSharding(mesh, PartitionSpec(DATA_AXES))
    return jax.tree.map(lambda _: sharding, batch_tree)


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def put_batch(local_batch, mesh: Mesh):
    """This process's part of a batch (numpy leaves, leading axis global_batch / processes) ->
    global jax.Arrays placed by `batch_shardings`."""
    shardings = batch_shardings(local_batch, mesh)
    return jax.tree.map(
        lambda x, s: jax.make_array_from_process_local_data(s, np.asarray(x)),
        local_batch,
        shardings,
    )


def local_batch_size(global_batch: int, mesh: Mesh) -> int:
    """The rows each process loads; the global batch must split evenly over the devices."""
    if global_batch % mesh.size:
        raise ValueError(f"batch size {global_batch} does not divide over {mesh.size} devices")
    return global_batch // jax.process_count()
