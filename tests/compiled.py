"""Reading a compiled program's HLO text: how many elements an operation evaluates."""

import functools
import math
import re


def evaluated(hlo: str, op: str) -> int:
    """Elements of ``op`` (an HLO opcode) a compiled program evaluates: each while loop's
    body times its known trip count, the costlier branch of a conditional, and inside a
    fusion once per element of the fusion's output (XLA's CPU kernels evaluate a fused
    operation for every output element that reads it: an operation fused into a
    broadcast or a concatenation of its copies runs once per copy). A fusion that
    updates a buffer in place (its root a ``dynamic-update-slice``) evaluates only the
    elements of the slice it writes."""
    comps, entry = {}, None
    for block in re.split(r"\n(?=\S.*\{\n)", hlo):
        words = block.split("\n", 1)[0].split(" ")
        name = (words[1] if words[0] == "ENTRY" else words[0]).lstrip("%")
        entry = name if words[0] == "ENTRY" else entry
        comps[name] = block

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
                trips = re.search(r'known_trip_count":\{"n":"(\d+)"', line)
                body = re.search(r"body=%([\w.\-]+)", line).group(1)
                total += (int(trips.group(1)) if trips else 1) * elements(body)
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
