"""Where the seed-stacked arrays live, and how one seed is read or written in them. Everything the loop keeps on
the device carries a leading SEED axis (one seed: length 1); a `Placement` puts that axis on one device or shards
it over several, and these helpers stack, slice and replace seeds.
"""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np


def stack(trees):
    """N pytrees of the same structure -> one with a leading axis of N."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def seed_slice(tree, k: int):
    """Seed k of a stacked pytree (a copy)."""
    return jax.tree_util.tree_map(lambda x: x[k], tree)


def seed_local(tree, k: int):
    """Seed k of a stacked pytree, read on the device that holds it: with the seeds sharded, `x[k]` would be a
    program over all devices (a masked all-reduce), this is a slice of one device's shard."""
    def one(x):
        if len(x.sharding.device_set) == 1:
            return x[k]
        for shard in x.addressable_shards:
            rows = range(x.shape[0])[shard.index[0]]
            if k in rows:
                return shard.data[k - rows.start]
        raise ValueError(f"seed {k} is on no device of this process")
    return jax.tree_util.tree_map(one, tree)


def seed_abstract(tree, placement):
    """Shapes/dtypes of ONE seed of a stacked pytree, placed by `placement` (a restore template that allocates
    nothing)."""
    return jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype, sharding=placement.one), tree)


class Placement:
    """Where the seed-stacked arrays live: all on the first device, or the seed axis sharded over `devices`
    (a 1-D mesh; each device holds its seeds' TrainState and replay and updates them without communication).
    `stacked`: the sharding of seed-stacked arrays; `one`: that of one seed's arrays."""

    def __init__(self, n_seeds: int, shard: bool | None = None):
        devices = jax.devices()
        if shard is None:
            shard = len(devices) > 1 and n_seeds % len(devices) == 0
        if shard and len(devices) > 1:
            if n_seeds % len(devices):
                raise ValueError(f"{n_seeds} seeds cannot be split evenly over {len(devices)} devices: pass a "
                                 f"multiple of {len(devices)} seeds, or --shard-seeds off")
            from jax.sharding import Mesh, NamedSharding, PartitionSpec

            self.mesh = mesh = Mesh(np.array(devices), ("seed",))
            self.devices = devices
            self.stacked, self.one = NamedSharding(mesh, PartitionSpec("seed")), NamedSharding(mesh, PartitionSpec())
        else:
            self.devices = devices[:1]
            self.stacked = self.one = jax.sharding.SingleDeviceSharding(devices[0])

    def put(self, tree):
        return jax.device_put(tree, self.stacked)

    def describe(self) -> str:
        d = self.devices[0]
        return (f"{len(self.devices)} x {d.device_kind}, seeds sharded" if len(self.devices) > 1
                else f"{d.device_kind}") + f" ({jax.default_backend()})"


@partial(jax.jit, donate_argnums=0)
def put_seed(tree, k, sub):
    """`tree` with seed k replaced by `sub` (in place: the stacked tree is donated)."""
    return jax.tree_util.tree_map(lambda x, y: x.at[k].set(y), tree, sub)
