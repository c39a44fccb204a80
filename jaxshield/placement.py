"""Seeds over devices: a 1-D mesh, one block of seeds per device, one program per block.

The seed axis is laid out by ``NamedSharding(seed_mesh(devices), PartitionSpec("seeds"))``:
every block holds ``ceil(S / N)`` seeds for ``S`` seeds on ``N`` devices, and the mesh
takes only the first ``ceil(S / ceil(S / N))`` devices, as many as those blocks need (1
seed on 64 devices runs on one; 5 on 4 in blocks of 2 on three). The last block is
padded to that size with copies of the first seed, and device ``i`` of the mesh holds
the ``i``-th contiguous block. A device left out would hold only padding: it costs the
host's cores as much as a real block and gives nothing. Each block is then run
by the *single-device* program of its batch, the same program on every device, rather
than by one program partitioned over the mesh. That is what makes a seed's results
independent of the device count: XLA optimises a partitioned module differently (it
keeps, for example, a division by a broadcast scalar that the one-device module turns
into a multiplication by its reciprocal), and those last-bit differences in the Adam
update grow, over thousands of decisions, into different actions. A seed's row of a
single-device ``vmap`` does not depend on the batch around it (on the CPU, where this is
tested: :mod:`jaxshield.rounding`, the DQN's ordered sums and
:func:`jaxshield.dqn.fit_sequence`), so blocks of 8 on four devices give the bits of one
batch of 32 on one.

Blocks run concurrently from a thread pool (XLA releases the GIL), each on its own
device with its own executable: the executions of one CPU device run one after the
other, so blocks sharing one device's executable would run no faster than one device
(measured: a 32-seed sweep at depth 4 on 2 devices, 8,200 against 16,800-19,100
decisions per second). On the CPU the devices' executables are the same machine code,
so the program is compiled once, for the first block's device, and every other device
loads a copy of that compiled program bound to itself (:class:`Serialized`), in a moment
and with the first block's bits; accelerators compile one per device. A ``shard_map``
over the mesh compiles once too, but gives other bits (as a partitioned module does).
With several processes (``jax.distributed``), each process holds and runs the blocks of
its own devices: :attr:`SeedLayout.local_seeds`.

>>> import numpy as np
>>> lay = layout(np.array([4, 7, 9]))
>>> lay.padded.size % len(lay.blocks) == 0, lay.local_seeds.tolist()
(True, [4, 7, 9])
>>> lay.padded.size == lay.per_device * len(lay.blocks)
True
"""

from __future__ import annotations

import io
import pickle
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxshield.catalog import MAX_SEEDS
from jaxshield.checkpoint import host_array, like_leaf
from jaxshield.checks import short


def seed_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh named ``"seeds"`` over ``devices`` (default: every visible device)."""
    given = devices
    try:
        devices = list(jax.devices() if devices is None else devices)
    except TypeError:  # not iterable
        devices = [given]
    if not devices or not all(isinstance(d, jax.Device) for d in devices):
        raise ValueError(f"devices={given!r} is invalid: give a non-empty list of jax "
                         "devices, e.g. jax.devices()[:2]")
    if len(set(devices)) != len(devices):
        raise ValueError(f"devices={given!r} is invalid: a device is listed twice")
    return Mesh(np.array(devices), ("seeds",))


@dataclass(frozen=True)
class SeedLayout:
    """Where every seed lives: the mesh's sharding and this process's blocks."""

    sharding: NamedSharding  # of the padded seed axis, over the devices the blocks need
    padded: np.ndarray  # int [P], the seeds padded to a multiple of the mesh's devices
    num_seeds: int  # S, the real seeds (the first S entries of ``padded``)
    # This process's devices in the mesh, in seed order: none when the blocks need only
    # other processes' devices.
    blocks: tuple[tuple[jax.Device, slice], ...]

    @property
    def per_device(self) -> int:
        """Seeds in every block (padding included), on every process alike."""
        return self.padded.size // self.sharding.mesh.devices.size

    @property
    def local_rows(self) -> np.ndarray:
        """Indices into ``padded`` of this process's blocks, concatenated in order."""
        return np.arange(0) if not self.blocks else np.concatenate(
            [np.arange(s.start, s.stop) for _, s in self.blocks])

    @property
    def local_seeds(self) -> np.ndarray:
        """This process's real seeds, padding dropped (all seeds on a single host).

        The padding comes last, so these are the first rows of :attr:`local_rows`.
        """
        rows = self.local_rows
        return self.padded[rows[rows < self.num_seeds]]


def layout(seeds: np.ndarray, devices: Sequence[jax.Device] | None = None) -> SeedLayout:
    """Assign ``seeds`` ``[S]`` to blocks of ``ceil(S / N)`` on the first of the ``N``
    devices, as many as the blocks need, and pad the last block (module doc)."""
    if seeds.size == 0:
        raise ValueError("seeds=[] is invalid: need at least one seed")
    given = seed_mesh(devices).devices.ravel().tolist()
    if not any(d.process_index == jax.process_index() for d in given):
        raise ValueError(f"devices={given!r} is invalid: none of them belongs to this "
                         f"process (process {jax.process_index()})")
    per_device = -(-seeds.size // len(given))
    mesh = seed_mesh(given[:-(-seeds.size // per_device)])
    padded = np.concatenate([seeds, np.repeat(seeds[:1], (-seeds.size) % per_device)])
    sharding = NamedSharding(mesh, PartitionSpec("seeds"))
    where = sharding.addressable_devices_indices_map(padded.shape)
    blocks = sorted(((d, slice(*idx[0].indices(padded.size))) for d, idx in where.items()),
                    key=lambda b: b[1].start)
    return SeedLayout(sharding, padded, int(seeds.size), tuple(blocks))


class BlockPool:
    """Runs one function on every block of a :class:`SeedLayout`, concurrently.

    A value is held as a list of per-block pytrees, each committed to its block's
    device. Use as a context manager (it owns a thread pool).
    """

    def __init__(self, lay: SeedLayout) -> None:
        self.layout = lay
        self._pool = ThreadPoolExecutor(max_workers=max(1, len(lay.blocks)))

    def __enter__(self) -> BlockPool:
        return self

    def __exit__(self, *exc) -> None:
        self._pool.shutdown(wait=True)

    @property
    def on_host(self) -> bool:
        """Every block is on a CPU device: they all share this host's memory."""
        return all(dev.platform == "cpu" for dev, _ in self.layout.blocks)

    def map(self, fn: Callable[[int, jax.Device, Any], Any], values: Sequence[Any]) -> list[Any]:
        """``[fn(i, device_i, values[i]) for each block i]``, run in parallel."""
        jobs = [self._pool.submit(fn, i, dev, v)
                for i, ((dev, _), v) in enumerate(zip(self.layout.blocks, values, strict=True))]
        return [j.result() for j in jobs]

    def compile(self, fn: Any, values: Sequence[Any], *args: Any) -> list[jax.stages.Compiled]:
        """The jitted ``fn(values[i], *args)`` compiled for every block.

        The blocks are of one size (:func:`layout` pads the seeds), so their programs
        differ only in their device. On CPU devices the first block's program is
        compiled and every other block gets a copy of it loaded on its own device
        (:class:`Serialized`). Otherwise (accelerators, or a copy this JAX cannot make)
        each block's program is lowered here and compiled in parallel.
        """
        compiled: list[jax.stages.Compiled | None] = [None] * len(values)
        if self.on_host and len(values) > 1:
            compiled[0] = fn.lower(values[0], *args).compile()
            program = Serialized.of(compiled[0])
            if program is not None:
                compiled = self.map(lambda i, d, c: c if i == 0 else program.load(d), compiled)
        # The rest: lowered here (tracing stays on this thread), compiled in parallel.
        lowered = [fn.lower(v, *args) if c is None else None
                   for c, v in zip(compiled, values, strict=True)]
        return self.map(lambda i, d, c: lowered[i].compile() if c is None else c, compiled)

    def call(self, compiled: Sequence[jax.stages.Compiled], values: Sequence[Any],
             *args: Any) -> list[Any]:
        """``[compiled[i](values[i], *args) for each block i]``, run in parallel."""
        return self.map(lambda i, d, v: compiled[i](v, *args), values)

    def scatter(self, tree: Any, like: Any = None) -> list[Any]:
        """A pytree with leading axis ``len(local_rows)`` (host or one device) -> blocks.

        With ``like`` (one block of the same pytree), the key data that :meth:`gather`
        returns for its PRNG key leaves becomes key arrays again.
        """
        if like is not None:
            tree = jax.tree.map(like_leaf, like, tree)
        rows = [s.stop - s.start for _, s in self.layout.blocks]
        cuts = [slice(end - n, end) for n, end in zip(rows, np.cumsum(rows), strict=True)]
        return [jax.device_put(jax.tree.map(lambda x, c=cut: x[c], tree), dev)
                for (dev, _), cut in zip(self.layout.blocks, cuts, strict=True)]

    def gather(self, values: Sequence[Any]) -> Any:
        """Blocks -> one host pytree of NumPy arrays, blocks concatenated on axis 0.

        PRNG key arrays come back as their key data (``jax.random.key_data``).
        """
        hosts = self.map(lambda i, d, v: jax.tree.map(host_array, v), values)
        return jax.tree.map(lambda *xs: np.concatenate(xs), *hosts)


class _OnDevice(pickle.Unpickler):
    """Reads what ``jax.experimental.serialize_executable.serialize`` wrote, with every
    device it names replaced by ``device`` and the executable loaded for ``device``."""

    def __init__(self, data: bytes, device: jax.Device) -> None:
        super().__init__(io.BytesIO(data))
        self.device = device

    def persistent_load(self, pid: tuple) -> Any:
        from jax._src.lib import xla_client as xc

        kind = pid[0]
        if kind == "device":
            return self.device
        if kind == "client":
            return self.device.client
        if kind == "exec":
            options = xc.CompileOptions()
            options.device_assignment = xc.DeviceAssignment.create(np.array([[self.device.id]]))
            return self.device.client.deserialize_executable(
                pid[1], xc.DeviceList((self.device,)), options)
        raise pickle.UnpicklingError(f"unknown persistent id {kind!r}")


@dataclass(frozen=True)
class Serialized:
    """A compiled single-device program as bytes, to load again as an executable of its
    own on another CPU device of this host: the same machine code, so the same bits,
    with no compilation (``jax.experimental.serialize_executable``'s format; only bytes
    this process made are ever loaded).

    >>> f = jax.jit(lambda x: 2 * x).lower(np.float32(1)).compile()
    >>> Serialized.of(f).load(jax.devices()[0])(np.float32(3)).item()
    6.0
    """

    data: bytes
    in_tree: Any
    out_tree: Any

    @classmethod
    def of(cls, compiled: jax.stages.Compiled) -> Serialized | None:
        """``compiled``'s bytes; ``None`` if this JAX cannot serialize it."""
        from jax.experimental import serialize_executable

        try:
            return cls(*serialize_executable.serialize(compiled))
        except Exception:  # noqa: BLE001  (an older or newer JAX: compile instead)
            return None

    def load(self, device: jax.Device) -> jax.stages.Compiled | None:
        """The program as an executable on ``device`` that reads and writes arrays on
        ``device``; ``None`` if this JAX cannot load it so (then compile for it)."""
        try:
            executable, args_info, no_kwargs = _OnDevice(self.data, device).load()
            if executable.host_callbacks or executable.ordered_effects:
                return None  # calls back into this process: not in the bytes
            loaded = executable.load()
            copy = jax.stages.Compiled(loaded, [], self.in_tree.unflatten(args_info),
                                       self.out_tree, no_kwargs=no_kwargs)
            shardings = jax.tree.leaves((copy.input_shardings, copy.output_shardings))
            on = {d for s in shardings for d in s.device_set}
            runs_on = list(loaded.xla_executable.local_devices())
        except Exception:  # noqa: BLE001  (an older or newer JAX: compile instead)
            return None
        return copy if runs_on == [device] and on <= {device} else None


def seed_keys(seeds: Sequence[int] | np.ndarray) -> jax.Array:
    """``[S]`` seeds -> ``[S]`` keys: seed ``s`` trains from ``jax.random.key(s)``."""
    return jax.vmap(jax.random.key)(np.asarray(seeds, np.uint32))


def resolve_seeds(seeds: int | Sequence[int]) -> np.ndarray:
    """``n -> [0 … n-1]`` (at most :data:`MAX_SEEDS`); a sequence is taken as given
    (distinct ints in ``[0, 2**32)``)."""
    if isinstance(seeds, (int, np.integer)) and not isinstance(seeds, bool):
        if seeds < 1:
            raise ValueError(f"seeds={seeds!r} is invalid: need at least one seed")
        if seeds > MAX_SEEDS:
            raise ValueError(f"seeds={seeds!r} is invalid: at most {MAX_SEEDS:,} seeds in a "
                             "run; sweep more as several runs of seed lists")
        return np.arange(int(seeds))
    try:
        arr = np.asarray(list(seeds))
    except TypeError:  # not iterable: a float, a bool, None
        arr = np.asarray([], float)
    said = f"seeds={short(seeds)} is invalid"
    if arr.ndim != 1 or arr.size == 0 or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{said}: give a count or a list of ints")
    if arr.size > MAX_SEEDS:
        raise ValueError(f"{said}: at most {MAX_SEEDS:,} seeds in a run ({arr.size:,} "
                         "given); sweep more as several runs of seed lists")
    outside = arr[(arr < 0) | (arr >= 2**32)]
    if outside.size:
        raise ValueError(f"{said}: seeds must be distinct and in [0, 2**32) (seed "
                         f"{outside[0]} is not)")
    values, counts = np.unique(arr, return_counts=True)
    if (counts > 1).any():
        twice, others = values[counts > 1], int((counts > 1).sum()) - 1
        more = f", and {others} other seed{'s' * (others > 1)} too" if others else ""
        raise ValueError(f"{said}: seeds must be distinct and in [0, 2**32) (seed "
                         f"{twice[0]} is given {counts[counts > 1][0]} times{more})")
    return arr
