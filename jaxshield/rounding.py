"""One rounding for every program on the CPU: multiplies and adds are never fused.

XLA's CPU backend always lets LLVM contract a multiply followed by an add into one
fused multiply-add (FMA), and whether it does depends on how the program was fused,
which depends on its shapes. The same seed's CartPole step then rounds differently
when it is computed beside 1, 2 or 3 other seeds, so the state a seed reaches, and in
time its whole run, would depend on the number of seeds per device and hence on the
number of devices, and a run resumed on another device count would not match the
uninterrupted one. Capping the instruction set at AVX (``--xla_cpu_max_isa=AVX``, which
has no FMA instructions) makes every multiply and every add round on its own, in every
program, whatever its shapes. It cost nothing measurable in this package's benchmarks:
the step and the small networks are bound by memory and latency, not by arithmetic.

Importing :mod:`jaxshield` adds that flag to ``XLA_FLAGS`` (:func:`cap_cpu_isa`), before
anything starts a backend, unless ``XLA_FLAGS`` already names ``--xla_cpu_max_isa``
(your choice is kept) or a backend is already running (the flag would be ignored: import
:mod:`jaxshield` before your first JAX computation). :func:`contracts_multiply_add` asks
this process's CPU backend whether it fuses, and :func:`jaxshield.run` warns when it
does. The flag touches only XLA's CPU code generation; accelerators are unaffected (and
nothing here is promised about their rounding).

>>> import jaxshield
>>> jaxshield.rounding.contracts_multiply_add()
False
"""

from __future__ import annotations

import functools
import os
import re
import sys

import numpy as np

FLAG = "--xla_cpu_max_isa=AVX"


def cap_cpu_isa() -> bool:
    """Add :data:`FLAG` to ``XLA_FLAGS`` if it can still take effect: ``True`` when it
    was added, ``False`` when ``XLA_FLAGS`` already names an ISA cap or a JAX backend
    has already started."""
    flags = os.environ.get("XLA_FLAGS", "")
    if re.search(r"--xla_cpu_max_isa\b", flags) or _backends_started():
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {FLAG}".strip()
    return True


def _backends_started() -> bool:
    if "jax" not in sys.modules:  # not even imported: none has started (nor is JAX loaded)
        return False
    try:
        from jax._src import xla_bridge
        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):  # no way to tell: assume not
        return False


@functools.cache
def contracts_multiply_add() -> bool:
    """Whether this process's CPU backend fuses ``x * y + z`` into one FMA.

    It compiles ``x * y + z`` for ``x = 1 + 2⁻²³, y = 1 − 2⁻²³, z = −1``: rounded
    separately the product is exactly ``1`` and the sum ``0``; fused, the sum is
    ``−2⁻⁴⁶``. ``False`` when there is no CPU backend.
    """
    import jax

    try:
        cpu = jax.local_devices(backend="cpu")[0]
    except RuntimeError:
        return False
    x, y, z = (jax.device_put(np.float32(v), cpu)
               for v in (1 + 2.0 ** -23, 1 - 2.0 ** -23, -1.0))
    return float(jax.jit(lambda a, b, c: a * b + c)(x, y, z)) != 0.0
