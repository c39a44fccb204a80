"""Reading a compiled program's HLO text: what it evaluates and how many kernels it runs.

Counts that do not depend on the machine's speed, beside the bench's timings: how many
elements of an operation a program evaluates (:func:`evaluated`, e.g. the sines of a
look-ahead against those of its raw steps) and how many kernels one call of it runs
(:func:`launches`). Both read ``jax.jit(f).lower(*args).compile().as_text()``.

>>> import jax, jax.numpy as jnp
>>> hlo = jax.jit(jnp.sin).lower(jnp.zeros(8)).compile().as_text()
>>> evaluated(hlo, "sine"), launches(hlo)
(8, 1)
"""

from __future__ import annotations

import functools
import math
import re

# What a compiled computation holds that runs no kernel of its own: values passed
# along, and control flow (whose bodies :func:`launches` counts).
_NO_KERNEL = frozenset({"parameter", "constant", "get-tuple-element", "tuple", "bitcast",
                        "while", "conditional", "call", "after-all", "opt-barrier"})


def _computations(hlo: str) -> tuple[dict, str]:
    """``({name: text}, entry name)`` of a compiled module's HLO text."""
    comps, entry = {}, None
    for block in re.split(r"\n(?=\S.*\{\n)", hlo):
        words = block.split("\n", 1)[0].split(" ")
        name = (words[1] if words[0] == "ENTRY" else words[0]).lstrip("%")
        entry = name if words[0] == "ENTRY" else entry
        comps[name] = block
    return comps, entry


def _trips(line: str) -> int:
    """A while loop's known trip count (1 when XLA does not know it)."""
    trips = re.search(r'known_trip_count":\{"n":"(\d+)"', line)
    return int(trips.group(1)) if trips else 1


def launches(hlo: str) -> int:
    """Kernels one call of a compiled program runs: every instruction that computes (a
    fusion, or an operation left unfused), each while loop's body times its known trip
    count (its condition not counted), the costlier branch of a conditional. On XLA's
    CPU backend each is one launch from the runtime, whatever its size: the fixed cost
    a program of many small kernels pays beside one of a few large ones."""
    comps, entry = _computations(hlo)

    @functools.cache
    def count(name: str) -> int:
        total = 0
        for line in comps[name].split("\n")[1:]:
            op = re.match(r"\s*(?:ROOT )?%[\w.\-]+ = (?:\(.*?\)|\S+) ([\w\-]+)\(", line)
            if not op:
                continue
            if op.group(1) == "while":
                body = re.search(r"body=%([\w.\-]+)", line).group(1)
                total += _trips(line) * count(body)
            elif op.group(1) == "conditional":
                branches = re.search(r"branch_computations=\{([^}]*)\}", line).group(1)
                total += max(count(b.strip().lstrip("%")) for b in branches.split(","))
            elif op.group(1) == "call":
                total += count(re.search(r"to_apply=%([\w.\-]+)", line).group(1))
            elif op.group(1) not in _NO_KERNEL:
                total += 1
        return total

    return count(entry)


def evaluated(hlo: str, op: str) -> int:
    """Elements of ``op`` (an HLO opcode) a compiled program evaluates: each while loop's
    body times its known trip count, the costlier branch of a conditional, and inside a
    fusion once per element of the fusion's output (XLA's CPU kernels evaluate a fused
    operation for every output element that reads it: an operation fused into a
    broadcast or a concatenation of its copies runs once per copy). A fusion that
    updates a buffer in place (its root a ``dynamic-update-slice``) evaluates only the
    elements of the slice it writes."""
    comps, entry = _computations(hlo)

    def size(shape: str) -> int:  # the largest array of a shape or a tuple of shapes
        return max(math.prod(int(d) for d in dims.split(",") if d)
                   for dims in re.findall(r"\[([\d,]*)\]", shape))

    def written(fusion: str) -> int:  # the elements a fused computation writes
        defs = {m.group(2): (m.group(1) is not None, m.group(3), m.group(4)) for m in (
            re.match(r"\s*(ROOT )?%([\w.\-]+) = (\(.*?\)|\S+) (.*)", line)
            for line in comps[fusion].split("\n")[1:]) if m}
        root = next(name for name, (is_root, _, _) in defs.items() if is_root)
        rest = defs[root][2]
        parts = re.findall(r"%([\w.\-]+)", rest) if rest.startswith("tuple(") else [root]

        def slice_or_all(name):  # an in-place update writes its update operand
            update = re.match(r"dynamic-update-slice\(%[\w.\-]+, %([\w.\-]+)", defs[name][2])
            return size(defs[update.group(1) if update else name][1])

        return max(slice_or_all(part) for part in parts)

    @functools.cache
    def elements(name, per_output=0):
        total = 0
        for line in comps[name].split("\n")[1:]:
            own = re.search(rf"= (\w+\[[\d,]*\])\S* {op}\(", line)
            if own:
                total += max(size(own.group(1)), per_output)
            if " while(" in line:
                body = re.search(r"body=%([\w.\-]+)", line).group(1)
                total += _trips(line) * elements(body)
                continue
            fused = re.search(r"= (\(.*?\)|\S+) fusion\(.*calls=%([\w.\-]+)", line)
            if fused:
                total += elements(fused.group(2), written(fused.group(2)))
                continue
            for callee in re.findall(r"(?:calls|to_apply)=%([\w.\-]+)", line):
                total += elements(callee)
            branches = re.search(r"branch_computations=\{([^}]*)\}", line)
            if branches:
                total += max(elements(b.strip().lstrip("%")) for b in branches.group(1).split(","))
        return total

    return elements(entry)
