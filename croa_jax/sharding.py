"""Splitting a batch over devices: one 1-D mesh, one padding rule, one ``shard_map`` wrapper.

Notation: a *batched* function or pytree has a leading axis B on every
argument, leaf and output (scenarios, runs, QPs). The batch is split along a
1-D mesh axis ``"batch"`` (:data:`BATCH_AXIS`) over ``k`` devices: on a GPU
host one share per GPU; on XLA:CPU started with
``--xla_force_host_platform_device_count=k`` (``croa-jax --host-devices``)
one share per thread. Used by the evaluation (README "Two commands"), the
tuning objective (:attr:`croa_jax.tuning.TuningConfig.shard_batch`) and
:func:`croa_jax.admm_qp.solve_qp_batch` (``devices=...``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

BATCH_AXIS = "batch"


def batch_mesh(devices=None):
    """1-D device mesh with axis ``"batch"`` over ``devices``.

    Args:
        devices: sequence of k ≥ 1 ``jax.Device`` (default: all of ``jax.devices()``).

    Returns:
        ``jax.sharding.Mesh`` of shape (k,) with axis name :data:`BATCH_AXIS`.

    Raises:
        ValueError: on an empty device list.
    """
    from jax.sharding import Mesh

    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("batch_mesh needs at least one device")
    return Mesh(np.array(devices), (BATCH_AXIS,))


def shard_batch(tree, mesh):
    """Place every leaf on ``mesh``, split along ``"batch"``.

    Args:
        tree: pytree of arrays (B, ...), B a multiple of the mesh size k.
        mesh: a :func:`batch_mesh`.

    Returns:
        The same pytree, each leaf (B, ...) with B / k rows on each device.
    """
    from jax.sharding import NamedSharding, PartitionSpec

    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec(BATCH_AXIS)))


def replicate(tree, mesh):
    """Place every leaf on every device of ``mesh``.

    Args:
        tree: pytree of arrays of any shape.
        mesh: a :func:`batch_mesh`.

    Returns:
        The same pytree, each leaf a full copy on every device.
    """
    from jax.sharding import NamedSharding, PartitionSpec

    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))


def pad_batch(tree, size: int):
    """Pad the leading axis of every leaf from B to ``size`` (≥ B) by repeating the last element.

    Args:
        tree: pytree of arrays (B, ...), B ≥ 1.
        size: the padded batch size.

    Returns:
        The same pytree with leaves (size, ...).

    Raises:
        ValueError: on an empty batch (nothing to repeat) or B > ``size``.
    """
    def pad(a):
        a = jnp.asarray(a)
        n = a.shape[0]
        if n == 0:
            raise ValueError("pad_batch: empty batch, nothing to repeat")
        if n > size:
            raise ValueError(f"pad_batch: batch of {n} is larger than size {size}")
        if n == size:
            return a
        return jnp.concatenate([a, jnp.repeat(a[-1:], size - n, axis=0)], axis=0)

    return jax.tree_util.tree_map(pad, tree)


def split_batch(fn, devices):
    """``fn`` with its batch split over ``devices`` (a ``shard_map`` on :func:`batch_mesh`).

    ``fn`` takes and returns pytrees whose every leaf has the leading batch
    axis B (B a multiple of ``len(devices)`` when it is called); each device
    runs ``fn`` on its B / k rows. With one device ``fn`` is returned as it is.
    Rows must not interact (``fn`` must be a per-row map such as a ``vmap``):
    then the result equals ``fn`` on the whole batch up to XLA's rounding for
    the smaller share.

    Args:
        fn: batched function of pytrees with leaves (B, ...).
        devices: sequence of k ``jax.Device``.

    Returns:
        A function with ``fn``'s signature and output shapes (B, ...).
    """
    devices = list(devices)
    if len(devices) <= 1:
        return fn
    from jax.sharding import PartitionSpec

    spec = PartitionSpec(BATCH_AXIS)
    return jax.shard_map(fn, mesh=batch_mesh(devices), in_specs=spec, out_specs=spec, check_vma=False)
