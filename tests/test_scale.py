"""Sharding over devices, checkpoint and resume (subprocesses with their own XLA flags)."""

import os
import signal
import socket
import subprocess
import sys
import textwrap
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxshield as js
from jaxshield import placement

SRC = textwrap.dedent("""
    import sys, numpy as np, jax, jaxshield as js
    import jaxshield.checkpoint as ckpt
    from jaxshield import placement
    assert len(jax.devices()) == 4, jax.devices()
    one = jax.devices()[:1]
    # Blocks of ceil(5 / 4) = 2 need three of the four devices: the fourth would hold
    # only padding, and is left out.
    lay = placement.layout(np.array([7, 1, 4, 9, 2]))
    assert lay.padded.tolist() == [7, 1, 4, 9, 2, 7]
    assert [(d.id, s.start, s.stop) for d, s in lay.blocks] == [(0, 0, 2), (1, 2, 4), (2, 4, 6)]
    assert lay.local_seeds.tolist() == [7, 1, 4, 9, 2] and lay.per_device == 2
    lone = placement.layout(np.array([3]))
    assert [d.id for d, _ in lone.blocks] == [0] and lone.padded.tolist() == [3]
    even = placement.layout(np.arange(9))
    assert [s.stop - s.start for _, s in even.blocks] == [3, 3, 3] and even.padded.size == 9
    # Learning from the first decisions on: the per-decision TD loss exposes any
    # last-bit difference in the parameters at once, long before an action flips.
    cfg = js.Config(preset="batched", shield="backtrack", depth=2, invalid_regions=1,
                    total_steps=600,
                    learning_starts=20)
    chunk = 200  # divides the 600 decisions: one chunk program per device, not two
    seeds = [0, 3, 5, 8, 9]  # not a multiple of the device count: blocks of 2 on three
    # Record where the blocks of every call ran: one block per device.
    call, ran_on = placement.BlockPool.call, []
    def recording(self, compiled, values, *args):
        outs = call(self, compiled, values, *args)
        ran_on.append([jax.tree.leaves(o)[0].devices() for o in outs])
        return outs
    def each_block_ran_on_its_own_device(devices=jax.devices()[:3]):
        return ran_on and all(r == [{d} for d in devices] for r in ran_on)
    placement.BlockPool.call = recording
    # Build each block on its own device too, as on accelerators (CPU devices share one
    # memory, so by default one device builds them all).
    on_host = placement.BlockPool.on_host
    placement.BlockPool.on_host = property(lambda self: False)
    _, four = js.run(cfg, seeds, progress=False, chunk_steps=chunk, keep_steps=True)
    placement.BlockPool.call, placement.BlockPool.on_host = call, on_host
    assert each_block_ran_on_its_own_device(), ran_on
    _, single = js.run(cfg, seeds, progress=False, devices=one, keep_steps=True)
    assert (single["loss"] != 0).sum() > 1000  # learning did happen
    # Blocks of another size are another program; with no multiply and add fused
    # (jaxshield.rounding) it rounds every seed as the single block does, bit for bit.
    for k in single:
        assert four[k].shape == single[k].shape == (5, 600), (k, four[k].shape)
        assert np.array_equal(four[k], single[k]), k

    # Killed after its first checkpoint (one chunk) on 1 device, resumed on 4 (one
    # padding row, which restarts afresh): the same result.
    path = sys.argv[1]
    save = ckpt.save
    def save_then_die(*args, **kwargs):
        save(*args, **kwargs)
        raise KeyboardInterrupt
    ckpt.save = save_then_die
    try:
        js.run(cfg, seeds, progress=False, chunk_steps=chunk, checkpoint=path, devices=one)
    except KeyboardInterrupt:
        pass
    ckpt.save = save
    # Resumed on the host's four devices (the default path on the CPU): the run compiles
    # its init and its chunk once each, not once per device, yet each block runs on a
    # device of its own, its own copy of the executable, since the executions of one CPU
    # device run one after the other (blocks sharing one device run no faster than one).
    compile_, compiled = jax.stages.Lowered.compile, []
    def counting(self, *args, **kwargs):
        compiled.append(self)
        return compile_(self, *args, **kwargs)
    jax.stages.Lowered.compile, placement.BlockPool.call, ran_on = counting, recording, []
    _, resumed = js.run(cfg, seeds, progress=False, chunk_steps=chunk, checkpoint=path,
                        resume=True, keep_steps=True)
    jax.stages.Lowered.compile, placement.BlockPool.call = compile_, call
    assert len(compiled) == 2, len(compiled)
    assert each_block_ran_on_its_own_device(), ran_on
    for k in single:
        assert np.array_equal(resumed[k], single[k]), k

    # A copy this JAX cannot load is compiled instead, for its own device only.
    load = placement.Serialized.load
    placement.Serialized.load = lambda self, d: None if d.id == 2 else load(self, d)
    jax.stages.Lowered.compile, compiled = counting, []
    with placement.BlockPool(placement.layout(np.arange(8))) as pool:
        xs = pool.scatter(np.arange(8, dtype=np.float32))
        triple = pool.compile(jax.jit(lambda x, k: x * k), xs, np.float32(3))
        outs = pool.call(triple, xs, np.float32(3))
        assert [o.devices() for o in outs] == [{d} for d in jax.devices()]
        assert np.array_equal(pool.gather(outs), np.arange(8) * 3)
    jax.stages.Lowered.compile, placement.Serialized.load = compile_, load
    assert len(compiled) == 2, len(compiled)  # the first block's and device 2's

    empty = js.Config(shield="none", invalid_regions=0, total_steps=300)  # no boxes at all
    on_one = js.run(empty, 3, progress=False, devices=one)
    on_four = js.run(empty, 3, progress=False, chunk_steps=100)
    np.testing.assert_array_equal(on_four.episode_returns, on_one.episode_returns)
    # One seed on the four devices: one block, on the first, the one-device run's bits.
    call, ran_on = placement.BlockPool.call, []
    placement.BlockPool.call = recording
    _, lone_four = js.run(cfg, [5], progress=False, chunk_steps=chunk, keep_steps=True)
    placement.BlockPool.call = call
    assert ran_on and all(r == [{jax.devices()[0]}] for r in ran_on), ran_on
    for k in single:
        assert np.array_equal(lone_four[k], single[k][2:3]), k
    print("OK")
""")


def test_four_devices_equal_one(tmp_path, subprocess_env):
    out = subprocess.run(
        [sys.executable, "-c", SRC, str(tmp_path / "run.ckpt.npz")], capture_output=True,
        text=True, timeout=900,
        env=subprocess_env(XLA_FLAGS="--xla_force_host_platform_device_count=4"),
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "OK" in out.stdout


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def test_two_processes_split_the_seeds_of_one_run(tmp_path, subprocess_env):
    """Two processes (2 CPU devices each) joined by jax.distributed: each writes its own
    seeds, and together they give exactly the single-process run. A ``train`` of one
    seed beside it needs no device of the second process: it trains nothing, writes
    nothing, and succeeds."""
    args = ["-m", "jaxshield.cli", "sweep", "--shield", "backtrack", "--depth", "2",
            "--regions", "1", "--seeds", "5", "--steps", "300", "--quiet"]
    one_seed = ["-m", "jaxshield.cli", "train", "--seeds", "1", "--steps", "50", "--quiet",
                "--out", str(tmp_path / "one" / "run.npz")]
    one_seed_sweep = [*args[:args.index("--seeds")], "--seeds", "1", "--steps", "50",
                      "--quiet", "--out", str(tmp_path / "sweep1")]
    procs = []
    for argv in ([*args, "--out", str(tmp_path / "hosts")], one_seed, one_seed_sweep):
        join = ["--coordinator", f"localhost:{_free_port()}", "--num-processes", "2",
                "--cpu-devices", "2"]
        procs += [subprocess.Popen([sys.executable, *argv, *join, "--process-id", str(i)],
                                   env=subprocess_env(), stdout=subprocess.PIPE,
                                   stderr=subprocess.PIPE, text=True) for i in range(2)]
    outs = []
    for p in procs:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err[-2000:]
        outs.append(out)
    assert "no seeds on this process" in outs[3] and "no seeds on this process" in outs[5]
    assert sorted(os.listdir(tmp_path / "one")) == ["run.process0.npz"]
    assert sorted(os.listdir(tmp_path / "sweep1")) == ["process0"]  # no folder for process 1
    assert js.load(tmp_path / "one" / "run.process0.npz").seeds.tolist() == [0]
    alone = subprocess.run([sys.executable, *args, "--out", str(tmp_path / "alone")],
                           env=subprocess_env(), capture_output=True, text=True, timeout=300)
    assert alone.returncode == 0, alone.stderr[-2000:]

    # Asked again for 8 seeds, each process compares its stored point with its own
    # seeds: process 0 holds 0-3 either way (skipped), process 1 held 4 of 4-7 (refused).
    eight = [*args[:args.index("--seeds")], "--seeds", "8", *args[args.index("--seeds") + 2:]]
    join = ["--coordinator", f"localhost:{_free_port()}", "--num-processes", "2",
            "--cpu-devices", "2", "--out", str(tmp_path / "hosts")]
    again = [subprocess.Popen([sys.executable, *eight, *join, "--process-id", str(i)],
                              env=subprocess_env(), stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for i in range(2)]
    (out0, err0), (_, err1) = (p.communicate(timeout=300) for p in again)
    assert again[0].returncode == 0 and "skipped" in out0, err0[-2000:]
    assert again[1].returncode == 2 and "holds another run (seeds [4] there" in err1, err1

    name = "backtrack-depth2-regions1.npz"
    parts = [js.load(tmp_path / "hosts" / f"process{i}" / name) for i in range(2)]
    whole = js.load(tmp_path / "alone" / name)
    # 5 seeds in blocks of 2 on 3 of the 4 devices: process 0 holds seeds 0-3, process 1 seed 4.
    assert [p.seeds.tolist() for p in parts] == [[0, 1, 2, 3], [4]]
    for f in ("episode_returns", "episode_lengths", "backtracks", "violations", "episodes"):
        joined = np.concatenate([_pad(getattr(p, f), getattr(whole, f)) for p in parts])
        assert np.array_equal(joined, getattr(whole, f), equal_nan=True), f


def _pad(part: np.ndarray, whole: np.ndarray) -> np.ndarray:
    """Per-episode arrays are NaN-padded to the run's longest seed: match the widths."""
    if part.ndim == 1:
        return part
    out = np.full((part.shape[0], whole.shape[1]), np.nan)
    out[:, : part.shape[1]] = part
    return out


LONG = textwrap.dedent("""
    import numpy as np, jax, jaxshield as js
    cfg = js.Config(shield="backtrack", depth=2, invalid_regions=1, total_steps=20_000)
    _, one = js.run(cfg, 32, progress=False, keep_steps=True, devices=jax.devices()[:1])
    for n in (2, 4):
        _, many = js.run(cfg, 32, progress=False, keep_steps=True, chunk_steps=3_000,
                         devices=jax.devices()[:n])
        for k in one:
            assert np.array_equal(one[k], many[k]), (n, k)
    print("OK")
""")


@pytest.mark.slow
def test_long_runs_agree_on_1_2_and_4_devices(subprocess_env):
    """The README's claim: 32 seeds × 20 000 decisions, every per-decision output."""
    out = subprocess.run([sys.executable, "-c", LONG], capture_output=True, text=True,
                         timeout=1800,
                         env=subprocess_env(XLA_FLAGS="--xla_force_host_platform_device_count=4"))
    assert out.returncode == 0, out.stderr[-2000:]
    assert "OK" in out.stdout


SWEEP = ["-m", "jaxshield.cli", "sweep", "--shield", "backtrack", "--depth", "2",
         "--regions", "1", "--seeds", "3", "--steps", "6000", "--chunk", "300", "--quiet"]


def test_killed_sweep_resumes_to_the_uninterrupted_result(tmp_path, subprocess_env):
    killed, clean = tmp_path / "killed", tmp_path / "clean"
    name = "backtrack-depth2-regions1"
    ckpt, final = killed / f"{name}.ckpt.npz", killed / f"{name}.npz"
    # Killed on 1 device, resumed on 2 (one padding row), compared with a run on 3:
    # checkpoints and results do not depend on the device count.
    proc = subprocess.Popen([sys.executable, *SWEEP, "--out", str(killed)], env=subprocess_env(),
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

    resumed = subprocess.run([sys.executable, *SWEEP, "--out", str(killed), "--resume",
                              "--cpu-devices", "2"],
                             env=subprocess_env(), capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert final.exists() and not ckpt.exists()
    whole = subprocess.run([sys.executable, *SWEEP, "--out", str(clean), "--cpu-devices", "3"],
                           env=subprocess_env(), capture_output=True, text=True, timeout=300)
    assert whole.returncode == 0, whole.stderr[-2000:]

    a, b = js.load(final), js.load(clean / f"{name}.npz")
    for f in ("episode_returns", "episode_lengths", "episode_backtracks", "violations",
              "backtracks", "resets", "solved_at", "episodes", "env_steps"):
        assert np.array_equal(getattr(a, f), getattr(b, f), equal_nan=True), f

    again = subprocess.run([sys.executable, *SWEEP, "--out", str(killed), "--resume"],
                           env=subprocess_env(), capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "skipped" in again.stdout
    assert (killed / "sweep.csv").read_text().count("\n") == 2


def test_a_copy_of_a_program_has_its_bits_and_one_that_calls_back_is_not_made():
    """A loaded copy runs the compiled program (the same outputs, on its device); a
    program that calls back into Python is compiled instead of copied (the callback is
    not in the bytes)."""
    x = np.linspace(-3, 3, 1001, dtype=np.float32)
    f = jax.jit(lambda v: jnp.sin(v) * 1.7 + v / 3).lower(x).compile()
    copy = placement.Serialized.of(f).load(jax.devices()[0])
    assert copy is not f and np.array_equal(copy(x), f(x))
    assert copy(x).devices() == {jax.devices()[0]}

    def noisy(v):
        jax.debug.callback(lambda _: None, v)
        return v * 2

    g = jax.jit(noisy).lower(x).compile()
    program = placement.Serialized.of(g)
    assert program is None or program.load(jax.devices()[0]) is None


@pytest.mark.parametrize("devices", [[], "cpu", [0], 3, "twice"])
def test_bad_device_lists_are_refused(devices):
    if devices == "twice":
        devices = jax.devices()[:1] * 2
    with pytest.raises(ValueError, match=r"devices=.* is invalid"):
        js.run(js.Config(shield="none", invalid_regions=0, total_steps=10), 1, progress=False,
               devices=devices)


def test_checkpoint_of_another_config_is_refused(tmp_path):
    path = tmp_path / "c.npz"
    cfg = js.Config(shield="none", invalid_regions=0, total_steps=200)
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


def test_a_resumed_runs_rate_and_times_cover_every_part(tmp_path):
    # The checkpoint records the seconds its decisions ran, so a run resumed from it
    # reports the rate of the whole run, not of the part after the resume (nothing, when
    # the checkpoint was complete: a rate of 0 before).
    cfg = js.Config(shield="none", invalid_regions=0, total_steps=200)
    ck = os.fspath(tmp_path / "c.npz")
    first = js.run(cfg, 2, progress=False, chunk_steps=100, checkpoint=ck,
                   keep_checkpoint=True)
    meta, leaves, steps = js.checkpoint.read(ck)
    assert meta["run_seconds"] > 0
    assert first.steps_per_second == 2 * 200 / meta["run_seconds"]
    # The calls' whole time and compiling too: the first call's, then each resume's added.
    assert first.wall_time >= meta["wall_seconds"] > meta["compile_seconds"] > 0
    assert first.compile_time == meta["compile_seconds"]
    again = js.run(cfg, 2, progress=False, checkpoint=ck, resume=True, keep_checkpoint=True)
    assert again.steps_per_second == first.steps_per_second
    assert again.compile_time > meta["compile_seconds"]  # its own initialisation added
    assert again.wall_time > meta["wall_seconds"] + (again.compile_time
                                                    - meta["compile_seconds"])
    # A checkpoint that records no time (an earlier version's): no rate, not 0.
    js.checkpoint.save(ck, leaves, steps, {k: v for k, v in meta.items() if k not in (
        "run_seconds", "wall_seconds", "compile_seconds")})
    unknown = js.run(cfg, 2, progress=False, checkpoint=ck, resume=True)
    assert np.isnan(unknown.steps_per_second)
    assert unknown.wall_time < meta["wall_seconds"]  # this call's alone
    assert np.array_equal(unknown.episode_returns, first.episode_returns, equal_nan=True)
