"""jaxshield.rounding: importing the package keeps XLA's CPU backend from fusing
multiplies and adds (fresh subprocesses: the flag acts only before a backend starts)."""

import ast
import os
import subprocess
import sys
import textwrap

import pytest

import jaxshield as js
from jaxshield import rounding

PROBE = textwrap.dedent("""
    import os, sys
    if sys.argv[1] == "jax-first":  # a computation starts the CPU backend first
        import jax.numpy as jnp
        jnp.zeros(1).block_until_ready()
    import jaxshield
    print(repr(os.environ.get("XLA_FLAGS", "")))
    print(jaxshield.rounding.contracts_multiply_add())
""")


def _probe(order, xla_flags=None):
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    if xla_flags is not None:
        env["XLA_FLAGS"] = xla_flags
    out = subprocess.run([sys.executable, "-c", PROBE, order], capture_output=True,
                         text=True, timeout=120, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    flags, fused = out.stdout.strip().splitlines()
    return ast.literal_eval(flags), fused == "True"


def _cpu_has_fma():
    try:
        with open("/proc/cpuinfo") as f:
            return " fma " in f.read()
    except OSError:
        return None


def test_importing_jaxshield_first_turns_fusing_off():
    flags, fused = _probe("jaxshield-first", "--xla_force_host_platform_device_count=2")
    assert flags == f"--xla_force_host_platform_device_count=2 {rounding.FLAG}"
    assert not fused


@pytest.mark.skipif(_cpu_has_fma() is not True, reason="needs a CPU with FMA instructions")
def test_a_backend_started_before_the_import_keeps_fusing_and_is_detected():
    flags, fused = _probe("jax-first")
    assert rounding.FLAG not in flags
    assert fused  # the probe sees the FMA that the flag would have turned off


@pytest.mark.skipif(_cpu_has_fma() is not True, reason="needs a CPU with FMA instructions")
def test_a_cap_named_in_xla_flags_is_kept():
    flags, fused = _probe("jaxshield-first", "--xla_cpu_max_isa=AVX2")
    assert flags == "--xla_cpu_max_isa=AVX2"
    assert fused  # AVX2 has FMA: the user's choice, kept


def test_this_process_does_not_fuse():
    # conftest and every test import jaxshield before any computation
    assert not rounding.contracts_multiply_add()


def test_run_warns_when_the_backend_fuses(monkeypatch):
    class Stop(Exception):
        pass

    def stop(*_, **__):
        raise Stop

    monkeypatch.setattr(rounding, "contracts_multiply_add", lambda: True)
    monkeypatch.setattr("jaxshield.results.make_parts", stop)
    with pytest.warns(UserWarning, match="fuses multiplies and adds"), pytest.raises(Stop):
        js.run(js.Config(total_steps=100), 1, progress=False)
