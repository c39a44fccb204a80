"""run() -> Results: seeds as given, the episode table, and atomic save/load."""

import dataclasses
import os

import numpy as np
import pytest

import jaxshield
from jaxshield import Config, Results, load
from jaxshield.results import EPISODE_COLUMNS, EVENT_FIELDS, resolve_seeds

CFG = Config(preset="batched", shield="backtrack", depth=1, invalid_regions=1, total_steps=800)


@pytest.fixture(scope="module")
def two_seeds():
    return jaxshield.run(CFG, seeds=[5, 7], progress=False, keep_steps=True)


@pytest.fixture(scope="module")
def seed_five():
    return jaxshield.run(CFG, seeds=[5], progress=False, keep_steps=True)


def _assert_results_equal(a: Results, b: Results):
    for f in dataclasses.fields(Results):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert isinstance(y, np.ndarray) and x.dtype == y.dtype, f.name
            np.testing.assert_array_equal(x, y, err_msg=f.name)  # NaN == NaN here
        else:
            assert x == y, f.name


def test_seed_lists_are_taken_as_given(two_seeds, seed_five):
    res, steps = two_seeds
    alone, alone_steps = seed_five
    np.testing.assert_array_equal(res.seeds, [5, 7])
    np.testing.assert_array_equal(alone.seeds, [5])
    # Seed 5 trains the same beside seed 7 as alone, every output bit for bit (the TD
    # loss too: jaxshield.rounding keeps the step from rounding by batch size).
    for k in steps:
        np.testing.assert_array_equal(steps[k][0], alone_steps[k][0], err_msg=k)
    n = int(alone.episodes[0])
    assert res.episodes[0] == n
    np.testing.assert_array_equal(res.episode_returns[0, :n], alone.episode_returns[0, :n])
    for name in ("violations", "backtracks", "resets", "dead_ends", "solved_at", "env_steps"):
        np.testing.assert_array_equal(getattr(res, name)[:1], getattr(alone, name), name)
    assert not np.array_equal(steps["action"][0], steps["action"][1])  # 7 is another seed


def test_totals_agree_with_the_steps(two_seeds):
    res, steps = two_seeds
    assert res.episode_returns.shape == (2, int(res.episodes.max()))
    np.testing.assert_array_equal(res.episodes, steps["done"].sum(1))
    np.testing.assert_array_equal(res.backtracks, steps["backtrack"].sum(1))
    np.testing.assert_array_equal(res.env_steps, (steps["action"] >= 0).sum(1))
    assert res.backtracks.sum() > 0
    # Per-episode sums cover the finished episodes only; the totals count every decision.
    assert (np.nansum(res.episode_backtracks, axis=1) <= res.backtracks).all()
    assert res.steps_per_second > 0 and res.wall_time >= res.compile_time > 0


def test_save_load_round_trip(two_seeds, tmp_path):
    res, _ = two_seeds
    assert res.episodes[0] != res.episodes[1]  # so one row is NaN-padded
    assert np.isnan(res.episode_returns).any()
    path = tmp_path / "sub" / "run.npz"  # the folder is created
    res.save(path)
    back = load(path)
    _assert_results_equal(back, res)
    assert back.config == res.config == CFG.to_dict()
    assert os.listdir(path.parent) == ["run.npz"]  # no temporary file left behind


def test_a_failed_save_leaves_no_partial_file(two_seeds, tmp_path, monkeypatch):
    res, _ = two_seeds
    good, fresh = tmp_path / "good.npz", tmp_path / "fresh.npz"
    res.save(good)
    before = good.read_bytes()

    def savez_then_fail(file, *args, **kwargs):
        file.write(b"PK\x03\x04 half an archive")
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", savez_then_fail)
    with pytest.raises(OSError, match="disk full"):
        res.save(good, overwrite=True)
    with pytest.raises(OSError, match="disk full"):
        res.save(fresh)
    monkeypatch.undo()
    assert good.read_bytes() == before  # the earlier file is intact
    _assert_results_equal(load(good), res)
    assert not fresh.exists()
    assert sorted(os.listdir(tmp_path)) == ["good.npz"]  # temporaries removed


def test_a_save_never_replaces_a_file_unless_asked(two_seeds, tmp_path, monkeypatch):
    """Not a file that was there before, nor one that appears while the results are
    written (a check before the rename would replace that one); ``overwrite=True``
    replaces."""
    res, _ = two_seeds
    mine = tmp_path / "run.npz"
    mine.write_bytes(b"my notes")
    with pytest.raises(FileExistsError, match=r"run\.npz.*overwrite=True"):
        res.save(mine)
    assert mine.read_bytes() == b"my notes"
    res.save(mine, overwrite=True)
    _assert_results_equal(load(mine), res)

    late = tmp_path / "late.npz"
    savez = np.savez

    def savez_while_a_file_appears(file, *args, **kwargs):
        late.write_bytes(b"written meanwhile")
        savez(file, *args, **kwargs)

    monkeypatch.setattr(np, "savez", savez_while_a_file_appears)
    with pytest.raises(FileExistsError, match="late.npz"):
        res.save(late)
    monkeypatch.undo()
    assert late.read_bytes() == b"written meanwhile"
    assert sorted(os.listdir(tmp_path)) == ["late.npz", "run.npz"]  # no temporary left


def test_a_save_through_a_link_writes_the_file_it_points_to(two_seeds, tmp_path):
    """The user's symbolic link stays a link; the file it names gets the results (a
    rename onto the link would have replaced the link and left its file as it was)."""
    res, _ = two_seeds
    store = tmp_path / "store"
    store.mkdir()
    (store / "run.npz").write_bytes(b"an older file")
    link = tmp_path / "run.npz"
    link.symlink_to(store / "run.npz")
    with pytest.raises(FileExistsError, match="overwrite=True"):
        res.save(link)  # the file it points to is there
    assert (store / "run.npz").read_bytes() == b"an older file"
    res.save(link, overwrite=True)
    assert link.is_symlink() and os.readlink(link) == os.fspath(store / "run.npz")
    _assert_results_equal(load(store / "run.npz"), res)
    assert sorted(os.listdir(store)) == ["run.npz"] and sorted(os.listdir(tmp_path)) == [
        "run.npz", "store"]


def test_episodes_table_rows_agree_with_the_arrays(two_seeds):
    res, _ = two_seeds
    rows = res.episodes_table()
    assert len(rows) == int(res.episodes.sum())
    assert tuple(rows[0]) == EPISODE_COLUMNS
    assert set(rows[0]) == {"seed", "episode", "score", "length", *EVENT_FIELDS}
    for row in rows:
        i = int(np.flatnonzero(res.seeds == row["seed"])[0])
        e = row["episode"] - 1
        assert row["score"] == res.episode_returns[i, e]
        assert row["length"] == res.episode_lengths[i, e]
        for k in EVENT_FIELDS:
            assert row[k] == getattr(res, f"episode_{k}")[i, e], k
    for i, seed in enumerate(res.seeds):
        mine = [r for r in rows if r["seed"] == seed]
        assert [r["episode"] for r in mine] == list(range(1, int(res.episodes[i]) + 1))
        assert sum(r["backtracks"] for r in mine) == np.nansum(res.episode_backtracks[i])
    assert sum(r["backtracks"] for r in rows) > 0


@pytest.mark.parametrize("seeds", [0, -3, [], [1, 1], [4, -1], [1.5, 2.0], ["a"], [True, False],
                                   True, 2.5, None, [[1, 2]], [2**32]],
                         ids=repr)
def test_bad_seeds_raise(seeds):
    with pytest.raises(ValueError, match="seeds=.* is invalid"):
        resolve_seeds(seeds)


def test_good_seeds():
    np.testing.assert_array_equal(resolve_seeds(3), [0, 1, 2])
    np.testing.assert_array_equal(resolve_seeds(np.int64(2)), [0, 1])
    np.testing.assert_array_equal(resolve_seeds([7, 5]), [7, 5])  # order kept
    np.testing.assert_array_equal(resolve_seeds(np.array([3, 9])), [3, 9])


def test_run_rejects_bad_arguments():
    with pytest.raises(ValueError, match="seeds"):
        jaxshield.run(CFG, seeds=[2, 2], progress=False)
    with pytest.raises(ValueError, match="chunk_steps"):
        jaxshield.run(CFG, seeds=1, chunk_steps=0, progress=False)
    with pytest.raises(ValueError, match="Config"):
        jaxshield.run({"shield": "none"}, seeds=1, progress=False)


def test_cartpole_solve_rules_apply_to_cartpole_only():
    """Three episodes scoring 200: solved at episode 2 by the paper's rule on CartPole;
    on Acrobot, whose returns are negative step counts, no CartPole rule is applied."""
    from jaxshield.results import summarise
    from jaxshield.runner import STEP_FIELDS

    t = 6
    steps = {k: np.zeros((1, t), dt) for k, dt in STEP_FIELDS.items()}
    steps["done"][0, 1::2] = True
    steps["episode_return"][0, 1::2] = 200.0
    steps["action"][:] = 1
    cart = summarise({"env_id": "CartPole-v1"}, np.array([0]), steps, 1.0, 0.0, 1.0)
    acro = summarise({"env_id": "Acrobot-v1"}, np.array([0]), steps, 1.0, 0.0, 1.0)
    assert cart.solved_at.tolist() == [2.0]
    assert np.isnan(acro.solved_at).all() and np.isnan(acro.solved_at_mean195).all()
    assert acro.episode_returns.tolist() == cart.episode_returns.tolist() == [[200.0] * 3]


def test_the_estimate_is_reached_from_the_package_alone(subprocess_env):
    """``jaxshield.results.estimate(cfg, seeds)``, as the README gives it, after only
    ``import jaxshield`` (a fresh process: no other import has loaded the module)."""
    import subprocess
    import sys

    code = ("import jaxshield as js; "
            "print(js.results.estimate(js.Config(total_steps=100), 2).describe())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, env=subprocess_env())
    assert out.returncode == 0 and out.stdout.startswith("look-ahead depth 4"), out.stderr
