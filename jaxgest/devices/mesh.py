"""Device placement: the meshes of a run and of a sweep (``jax.sharding``), batches split over the 'data' axis,
replication, and each process's rows of a global batch in a process group."""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

Batch = dict[str, np.ndarray]

# --------------------------------------------------------------------------- devices


def data_mesh():
    """A 1-D ``jax.sharding.Mesh`` over every device (of every process in a process group), axis 'data'."""
    import jax

    return jax.sharding.Mesh(np.asarray(jax.devices()), ("data",))


SETTINGS = "settings"  # the mesh axis of a sweep's settings (``settings_mesh``)


def settings_mesh(settings: int):
    """A 2-D mesh ('settings', 'data') for a sweep of ``settings`` in a process group: one row per process, its
    devices along 'data', so each process trains settings / P of them on whole batches. None for one process,
    a count that does not divide over the processes, or processes with unequal device counts."""
    import jax

    procs = jax.process_count()
    rows = [[d for d in jax.devices() if d.process_index == i] for i in range(procs)]
    if procs == 1 or settings % procs or len({len(r) for r in rows}) != 1:
        return None
    return jax.sharding.Mesh(np.asarray(rows), (SETTINGS, "data"))


def splits_settings(mesh) -> bool:
    """Whether ``mesh`` splits a sweep's settings over its processes (``settings_mesh``)."""
    return mesh is not None and SETTINGS in mesh.axis_names


def settings_sharding(mesh):
    """A stacked tree's leading S axis split along 'settings' (each process: its settings, whole on its devices)."""
    import jax

    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(SETTINGS))


def place(tree: Any, mesh=None) -> Any:
    """A state or weights on the mesh: replicated (``replicate``), or on a settings mesh split along its leading S
    axis (every process gives the same whole host copy and keeps its settings)."""
    import jax

    if not splits_settings(mesh):
        return replicate(tree, mesh)
    return jax.device_put(jax.device_get(tree), settings_sharding(mesh))


def gather(tree: Any, mesh=None) -> Any:
    """``tree`` whole on every device (what ``jax.device_get`` and a checkpoint read);
    unchanged but on a settings mesh."""
    return _gatherer(mesh)(tree) if splits_settings(mesh) else tree


@functools.lru_cache(maxsize=8)
def _gatherer(mesh):
    import jax

    return jax.jit(lambda tree: tree, out_shardings=replicated(mesh))


def over_settings(step, mesh=None):
    """``step(state_S, batch, weights_S)`` of a sweep run per process on its settings (``jax.shard_map`` over
    'settings'; 'data' left to XLA); unchanged without a settings mesh. Every output has a leading S axis."""
    import jax

    if not splits_settings(mesh):
        return step
    split, whole = jax.sharding.PartitionSpec(SETTINGS), jax.sharding.PartitionSpec()
    return jax.shard_map(step, mesh=mesh, in_specs=(split, whole, split), out_specs=split, axis_names={SETTINGS})


def _batch_sharding(mesh):
    import jax

    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))


def replicated(mesh):
    """The sharding of a value every device of ``mesh`` holds whole."""
    import jax

    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())


def process_rows(batch_size: int, mesh=None) -> np.ndarray | None:
    """The rows of a global batch of ``batch_size`` that this process's devices hold (None: all, one process).

    In a process group each process builds only these rows (``make_batch(rows=...)``); ``shard_batch``
    assembles the global batch from them.
    """
    if mesh is None:
        return None
    sharding = _batch_sharding(mesh)
    if sharding.is_fully_addressable:
        return None
    slices = {
        (s[0].start or 0, batch_size if s[0].stop is None else s[0].stop)
        for s in sharding.addressable_devices_indices_map((batch_size,)).values()
    }
    return np.concatenate([np.arange(a, b) for a, b in sorted(slices)]).astype(np.int64)


def shard_batch(batch: Batch, mesh=None) -> dict[str, Any]:
    """Put a host batch on device(s): split along B over the mesh's 'data' axis (one device without a mesh).

    In a process group ``batch`` holds this process's rows (``process_rows``) and the result is the
    global batch (``jax.make_array_from_process_local_data``).
    """
    import jax
    import jax.numpy as jnp

    if mesh is None:
        return {k: jnp.asarray(v) for k, v in batch.items()}
    sharding = _batch_sharding(mesh)
    if splits_settings(mesh):  # every process holds the whole batch (its devices span 'data')
        return {k: jax.make_array_from_process_local_data(sharding, v, v.shape) for k, v in batch.items()}
    if not sharding.is_fully_addressable:
        return {k: jax.make_array_from_process_local_data(sharding, v) for k, v in batch.items()}
    return {k: jax.device_put(v, sharding) for k, v in batch.items()}


def replicate(tree: Any, mesh=None) -> Any:
    """``tree`` on every device of the mesh (unchanged without one); in a process group,
    from every process's equal copy."""
    import jax

    if mesh is None:
        return tree
    sharding = replicated(mesh)
    if not sharding.is_fully_addressable:
        tree = jax.device_get(tree)  # host values: a process's own device arrays cannot be put on another's devices
    return jax.device_put(tree, sharding)
