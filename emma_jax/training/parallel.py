"""Devices: the mesh, the logical-axis rules, shardings, global batches, and the thin pmap path.

Mesh axes are `data` and `model`. Parameters carry logical axis names (docs/design.md); one rules
table maps them to mesh axes. Presets: "data_parallel" (everything replicated), "fsdp" (the
`embed` dimension of every weight sharded over `data`), "tensor_parallel" (heads, mlp, vocab over
`model`) and "fsdp_tensor_parallel" (both). A dimension that a mesh axis does not divide is left
replicated (vocabulary padding, `vocab_pad_multiple`, makes the vocabulary divide).
"""

from __future__ import annotations

from typing import Any, Callable, Mapping, Sequence

import flax.linen as nn
import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

DATA_AXIS = "data"
MODEL_AXIS = "model"
PMAP_AXIS = "batch"

Rules = tuple[tuple[str, str | None], ...]

_TENSOR_PARALLEL = (("vocab", MODEL_AXIS), ("heads", MODEL_AXIS), ("mlp", MODEL_AXIS))
RULE_PRESETS: dict[str, Rules] = {
    "data_parallel": (),
    "fsdp": (("embed", DATA_AXIS),),
    "tensor_parallel": _TENSOR_PARALLEL,
    "fsdp_tensor_parallel": (("embed", DATA_AXIS),) + _TENSOR_PARALLEL,
}


def create_mesh(data: int = -1, model: int = 1, devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A (data, model) mesh over `devices` (default all); data=-1 takes what model leaves."""
    devices = list(jax.devices() if devices is None else devices)
    if data == -1:
        if len(devices) % model:
            raise ValueError(f"model axis {model} does not divide the {len(devices)} devices")
        data = len(devices) // model
    if data * model != len(devices):
        raise ValueError(f"mesh data={data} x model={model} needs {data * model} devices, have {len(devices)}")
    return Mesh(np.asarray(devices).reshape(data, model), (DATA_AXIS, MODEL_AXIS))


def logical_axis_rules(rules: str | Sequence[Sequence[str | None]]) -> Rules:
    """The rules table from a preset name or an explicit list of (logical name, mesh axis or None)."""
    if isinstance(rules, str):
        if rules not in RULE_PRESETS:
            raise ValueError(f"unknown sharding rules {rules!r}; presets are {sorted(RULE_PRESETS)}")
        return RULE_PRESETS[rules]
    table = tuple((str(name), None if axis is None else str(axis)) for name, axis in rules)
    for name, axis in table:
        if axis not in (None, DATA_AXIS, MODEL_AXIS):
            raise ValueError(f"rule {name!r} -> {axis!r}: mesh axes are {DATA_AXIS!r} and {MODEL_AXIS!r}")
    return table


def _divisible_spec(spec: PartitionSpec, shape: Sequence[int], mesh: Mesh) -> PartitionSpec:
    """`spec` with every mesh axis that does not divide its dimension dropped (replicated)."""
    out = []
    for dim, axes in zip(shape, tuple(spec) + (None,) * (len(shape) - len(spec))):
        names = (axes,) if isinstance(axes, str) else tuple(axes or ())
        size = int(np.prod([mesh.shape[n] for n in names])) if names else 1
        out.append(axes if dim % size == 0 else None)
    return PartitionSpec(*out)


def tree_shardings(boxed_tree: Any, mesh: Mesh, rules: Rules) -> Any:
    """NamedShardings (unboxed tree) for a tree whose leaves may be logically partitioned boxes.

    Works on params, on a whole train state built from boxed params (optimizer moments keep the
    boxes), and on their abstract (eval_shape) versions; unboxed leaves are replicated.
    """
    specs = nn.get_partition_spec(boxed_tree)
    mesh_specs = nn.logical_to_mesh(specs, rules)
    shapes = nn.meta.unbox(boxed_tree)
    return jax.tree.map(
        lambda spec, x: NamedSharding(mesh, _divisible_spec(spec, x.shape, mesh)),
        mesh_specs,
        shapes,
        is_leaf=lambda x: isinstance(x, PartitionSpec),
    )


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (example) axis over `data`, the rest replicated."""
    return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def check_batch_size(global_batch_size: int, data_parallel: int, grad_accum_steps: int = 1) -> None:
    """Fail at start, with the numbers, when the batch does not split over devices and micro-batches."""
    if global_batch_size % (data_parallel * grad_accum_steps):
        raise ValueError(
            f"batch_size {global_batch_size} is not divisible by data-parallel size {data_parallel}"
            + (f" x grad_accum_steps {grad_accum_steps}" if grad_accum_steps > 1 else "")
        )


def global_batch(local_batch: Mapping[str, np.ndarray], mesh: Mesh) -> dict[str, jax.Array]:
    """This process's rows (its contiguous slice of the global batch) as global arrays on `mesh`."""
    sharding = batch_sharding(mesh)
    return {k: jax.make_array_from_process_local_data(sharding, np.asarray(v)) for k, v in local_batch.items()}


def process_rows(global_batch_size: int) -> slice:
    """The rows of the global batch that this process loads (processes own contiguous slices)."""
    per_process = global_batch_size // jax.process_count()
    start = jax.process_index() * per_process
    return slice(start, start + per_process)


def pmap_step(step_fn: Callable, **static) -> Callable:
    """`step_fn(state, batch, axis_name=..., **static)` pmapped over local devices, state donated.

    The state is replicated (`replicate_state`), the batch split with `shard_for_pmap`; the per-
    device function is the same one that shard_map could run.
    """

    def per_device(state, batch):
        return step_fn(state, batch, axis_name=PMAP_AXIS, **static)

    return jax.pmap(per_device, axis_name=PMAP_AXIS, donate_argnums=(0,))


def shard_for_pmap(batch: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """(B, ...) -> (local devices, B / devices, ...), in device order."""
    n = jax.local_device_count()
    out = {}
    for k, v in batch.items():
        v = np.asarray(v)
        if v.shape[0] % n:
            raise ValueError(f"batch of {v.shape[0]} rows is not divisible by {n} local devices")
        out[k] = v.reshape((n, v.shape[0] // n) + v.shape[1:])
    return out


def replicate_state(state: Any) -> Any:
    """A copy of `state` on every local device (leading device axis)."""
    devices = jax.local_devices()
    return jax.tree.map(lambda x: _replicate_leaf(x, devices), state)


def _replicate_leaf(x: Any, devices: Sequence[jax.Device]) -> jax.Array:
    x = np.asarray(x)
    shards = [jax.device_put(x[None], d) for d in devices]
    mesh = Mesh(np.asarray(devices), (PMAP_AXIS,))
    sharding = NamedSharding(mesh, PartitionSpec(PMAP_AXIS))
    return jax.make_array_from_single_device_arrays((len(devices),) + x.shape, sharding, shards)


def unreplicate(tree: Any) -> Any:
    """The first device's copy of a pmapped tree."""
    return jax.tree.map(lambda x: x[0], tree)
