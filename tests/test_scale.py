"""Sharding over devices, checkpoint and resume (subprocesses with their own XLA flags)."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import jax
import numpy as np

import jaxshield as js

SRC = textwrap.dedent("""
    import sys, numpy as np, jax, jaxshield as js
    assert len(jax.devices()) == 4, jax.devices()
    cfg = js.Config(shield="backtrack", depth=2, invalid_regions=1, total_steps=400)
    seeds = [0, 3, 5]  # not a multiple of the device count
    # Several chunks: the runner goes back in with the shardings the last chunk gave it.
    sharded = js.run(cfg, seeds, progress=False, chunk_steps=150)
    single = js.run(cfg, seeds, progress=False, devices=jax.devices()[:1])
    empty = js.Config(total_steps=300)  # zero-size unsafe set: no boxes at all
    on_one = js.run(empty, 3, progress=False, devices=jax.devices()[:1])
    on_four = js.run(empty, 3, progress=False, chunk_steps=100)
    np.testing.assert_array_equal(on_four.episode_returns, on_one.episode_returns)
    for f in ("episode_returns", "episode_backtracks", "violations", "backtracks", "episodes"):
        a, b = getattr(sharded, f), getattr(single, f)
        assert a.shape[0] == 3, (f, a.shape)
        assert np.array_equal(a, b, equal_nan=True), f
    print("OK")
""")


def _env(**extra):
    env = dict(os.environ, JAX_PLATFORMS="cpu", **extra)
    return env


def test_four_devices_equal_one():
    out = subprocess.run(
        [sys.executable, "-c", SRC], capture_output=True, text=True, timeout=300,
        env=_env(XLA_FLAGS="--xla_force_host_platform_device_count=4"),
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "OK" in out.stdout


SWEEP = ["-m", "jaxshield.cli", "sweep", "--shield", "backtrack", "--depth", "2",
         "--regions", "1", "--seeds", "3", "--steps", "6000", "--chunk", "300", "--quiet"]


def test_killed_sweep_resumes_to_the_uninterrupted_result(tmp_path):
    killed, clean = tmp_path / "killed", tmp_path / "clean"
    name = "backtrack-depth2-regions1"
    ckpt, final = killed / f"{name}.ckpt.npz", killed / f"{name}.npz"
    proc = subprocess.Popen([sys.executable, *SWEEP, "--out", str(killed)], env=_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 240
    while not ckpt.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert ckpt.exists() and not final.exists(), "the sweep must be killed mid-run"
    # A stray temporary file (as a kill during a write leaves) is never read.
    stale = killed / "junk.partial"
    stale.write_bytes(b"not a checkpoint")

    resumed = subprocess.run([sys.executable, *SWEEP, "--out", str(killed), "--resume"],
                             env=_env(), capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert final.exists() and not ckpt.exists()
    whole = subprocess.run([sys.executable, *SWEEP, "--out", str(clean)], env=_env(),
                           capture_output=True, text=True, timeout=300)
    assert whole.returncode == 0, whole.stderr[-2000:]

    a, b = js.load(final), js.load(clean / f"{name}.npz")
    for f in ("episode_returns", "episode_lengths", "episode_backtracks", "violations",
              "backtracks", "resets", "solved_at", "episodes", "env_steps"):
        assert np.array_equal(getattr(a, f), getattr(b, f), equal_nan=True), f

    again = subprocess.run([sys.executable, *SWEEP, "--out", str(killed), "--resume"],
                           env=_env(), capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "skipped" in again.stdout
    assert (killed / "sweep.csv").read_text().count("\n") == 2


def test_checkpoint_of_another_config_is_refused(tmp_path):
    path = tmp_path / "c.npz"
    cfg = js.Config(total_steps=200)
    runner_cfg = cfg.replace(total_steps=400)
    # Leave a checkpoint of the 400-step run behind, then resume with another config.
    init, _ = js.train.make_parts(runner_cfg)
    runner = jax.vmap(init)(jax.vmap(jax.random.key)(np.arange(2, dtype=np.uint32)))
    js.checkpoint.save(os.fspath(path), runner, {}, {"identity": {"other": 1}, "done_steps": 1})
    try:
        js.run(cfg, 2, progress=False, checkpoint=path, resume=True)
    except ValueError as e:
        assert "another configuration" in str(e)
    else:
        raise AssertionError("a foreign checkpoint must be refused")


def test_chunked_checkpointed_run_equals_plain_run(tmp_path):
    cfg = js.Config(shield="backtrack", depth=1, invalid_regions=1, total_steps=500)
    plain = js.run(cfg, [1, 2], progress=False)
    ck = tmp_path / "run.ckpt.npz"
    chunked = js.run(cfg, [1, 2], progress=False, chunk_steps=120, checkpoint=ck)
    assert not ck.exists()  # removed once complete
    assert np.array_equal(plain.episode_returns, chunked.episode_returns, equal_nan=True)
    assert np.array_equal(plain.backtracks, chunked.backtracks)
