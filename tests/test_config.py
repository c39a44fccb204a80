"""Config: eager validation with messages that say what to change, presets, overrides."""

import dataclasses
import json
import math
import re

import jax.numpy as jnp
import pytest

import jaxshield
from jaxshield import Boxes, Config, Hyper
from jaxshield.canopy import canopy_bytes
from jaxshield.config import PRESET_HYPER
from jaxshield.lookahead import tree_bytes


def _raises(field: str, value: str, allowed: str, **kwargs):
    """``Config(**kwargs)`` raises a ValueError naming the field, the value and the rule."""
    with pytest.raises(ValueError, match=re.escape(f"Config.{field}={value}")) as info:
        Config(**kwargs)
    assert allowed in str(info.value), str(info.value)
    return str(info.value)


# (kwargs, field, repr of the value, a fragment of what is allowed)
BAD = [
    ({"depth": -1}, "depth", "-1", ">= 0"),
    ({"depth": True}, "depth", "True", "int"),
    ({"depth": 3.0}, "depth", "3.0", "int"),
    ({"memory": 0}, "memory", "0", ">= 1"),
    ({"memory": True}, "memory", "True", "int"),
    ({"memory": 4, "thresh": 5}, "thresh", "5", "<= memory (4)"),
    ({"thresh": 0}, "thresh", "0", ">= 1"),
    ({"max_backtracks": 0}, "max_backtracks", "0", ">= 1"),
    ({"buffer_size": 10, "batch_size": 20}, "batch_size", "20", "<= buffer_size (10)"),
    ({"batch_size": True}, "batch_size", "True", "int"),
    ({"buffer_size": 0}, "buffer_size", "0", ">= 1"),
    ({"train_every": 0}, "train_every", "0", ">= 1"),
    ({"preset": "fancy"}, "preset", "'fancy'", "'paper', 'batched', 'tuned'"),
    ({"shield": "wall"}, "shield", "'wall'", "'none', 'mask', 'reset', 'backtrack'"),
    ({"env_id": "Pong-v0"}, "env_id", "'Pong-v0'", "CartPole-v1"),
    ({"on_violation": "ignore"}, "on_violation", "'ignore'", "'halt', 'end_episode'"),
    ({"loss": "l1"}, "loss", "'l1'", "'mse', 'huber', 'mse_outputs'"),
    ({"reward": "total"}, "reward", "'total'", "'step', 'cumulative'"),
    ({"gradient_steps": 0}, "gradient_steps", "0", "in [1, 1000]"),
    ({"gradient_steps": 2.0}, "gradient_steps", "2.0", "int"),
    ({"kernel_init": "zeros"}, "kernel_init", "'zeros'", "'lecun_normal', 'glorot_uniform'"),
    ({"optimizer": "sgd"}, "optimizer", "'sgd'", "'adam', 'keras_adam'"),
    ({"adam_eps": -1e-7}, "adam_eps", "-1e-07", "in [0.0, inf]"),
    ({"sample_distinct": 1}, "sample_distinct", "1", "bool"),
    ({"learn_on_terminal": "no"}, "learn_on_terminal", "'no'", "bool"),
    ({"buffer_size": 30, "gradient_steps": 40, "batch_size": 1, "sample_distinct": True},
     "gradient_steps", "40", "must fit in buffer_size (30)"),
    ({"eps_schedule": "cosine"}, "eps_schedule", "'cosine'", "'exp', 'linear'"),
    ({"lr": math.nan}, "lr", "nan", "finite"),
    ({"lr": math.inf}, "lr", "inf", "finite"),
    ({"lr": 0.0}, "lr", "0.0", "> 0"),
    ({"lr": -1e-3}, "lr", "-0.001", "[0.0, inf]"),
    ({"gamma": 1.5}, "gamma", "1.5", "[0.0, 1.0]"),
    ({"gamma": -0.1}, "gamma", "-0.1", "[0.0, 1.0]"),
    ({"gamma": math.nan}, "gamma", "nan", "finite"),
    ({"eps_start": 1.2}, "eps_start", "1.2", "[0.0, 1.0]"),
    ({"total_steps": 0}, "total_steps", "0", "[1, "),
    ({"total_steps": -5}, "total_steps", "-5", "[1, "),
    ({"total_steps": True}, "total_steps", "True", "int"),
    ({"hidden": (36, 0)}, "hidden", "(36, 0)", "positive ints"),
    ({"hidden": ()}, "hidden", "()", "non-empty"),
    ({"hidden": (36, 2.5)}, "hidden", "(36, 2.5)", "positive ints"),
    ({"hidden": (True, 8)}, "hidden", "(True, 8)", "positive ints"),
    ({"nan_index": 4}, "nan_index", "4", "[0, 3]"),
    ({"invalid_regions": -1}, "invalid_regions", "-1", "[0, 64]"),
    ({"fail_reward": math.nan}, "fail_reward", "nan", "finite"),
    ({"realise_unsafe": 1}, "realise_unsafe", "1", "bool"),
    ({"double": 1}, "double", "1", "bool"),
]


@pytest.mark.parametrize(("kwargs", "field", "value", "allowed"), BAD,
                         ids=[f"{b[1]}={b[2]}" for b in BAD])
def test_bad_field_raises_naming_field_value_and_rule(kwargs, field, value, allowed):
    _raises(field, value, allowed, **kwargs)


def test_huge_depth_says_how_much_memory_it_needs():
    cfg = Config(shield="backtrack", depth=40)  # a config is data: valid on any machine
    with pytest.raises(ValueError, match=r"depth=40 is invalid") as e:
        jaxshield.run(cfg, seeds=1, progress=False)  # refused before anything is traced
    msg = str(e.value)
    # CartPole: 2 actions, 4 observations; the tree and the canopy the run carries.
    need = (tree_bytes(2, 4, 40) + canopy_bytes(2, 4, 40)) / 2**30
    assert f"{need:.1f} GiB" in msg
    assert "lower depth" in msg


def test_memory_check_counts_every_seed_on_a_device():
    from jaxshield.lookahead import check_fits, memory_limit

    depth = next(d for d in range(60) if tree_bytes(2, 4, d) * 64 > memory_limit())
    check_fits(2, 4, depth, trees=1)  # one tree fits ...
    with pytest.raises(ValueError, match="for 64 seeds") as e:
        check_fits(2, 4, depth, trees=64)  # ... sixty-four do not
    assert str(e.value).endswith("lower depth or run fewer seeds on a device")
    with pytest.raises(ValueError) as e:  # one does not fit either: fewer seeds won't do
        check_fits(2, 4, depth + 40, trees=64)
    assert str(e.value).endswith("lower depth"), str(e.value)


def test_memory_check_counts_trees_and_runners_together(monkeypatch):
    """Trees that fit and runners that fit may not fit together: refused, naming the
    field of the larger part; a limit above their sum lets them through."""
    from jaxshield import lookahead, runner

    cfg = Config(preset="paper", shield="backtrack", depth=14)
    trees = 8 * (tree_bytes(2, 4, 14) + canopy_bytes(2, 4, 14))
    runners = 8 * runner.runner_bytes(cfg)
    assert trees > runners  # the look-ahead's part is the larger one here
    for limit, refused in ((trees + runners - 1, True), (trees + runners, False)):
        for module in (lookahead, runner):
            monkeypatch.setattr(module, "memory_limit", lambda limit=limit: limit)
        if not refused:
            runner.check_memory(cfg, 8)
            continue
        with pytest.raises(ValueError) as e:
            runner.check_memory(cfg, 8)
        msg = str(e.value)
        assert msg.startswith("depth=14 is invalid: 8 seeds' look-ahead trees"), msg
        assert "together" in msg and "lower depth or run fewer seeds" in msg
    small = cfg.replace(depth=2)  # now the replay is the larger part
    limit = runners + 8 * (tree_bytes(2, 4, 2) + canopy_bytes(2, 4, 2)) - 1
    for module in (lookahead, runner):
        monkeypatch.setattr(module, "memory_limit", lambda: limit)
    with pytest.raises(ValueError, match=r"^buffer_size=100000 is invalid"):
        runner.check_memory(small, 8)


def test_unsafe_boxes_of_the_wrong_width():
    wrong = Boxes(low=jnp.zeros((1, 3)), high=jnp.ones((1, 3)))
    msg = _raises("unsafe", "'Boxes[1, 3]'", "width 4", unsafe=wrong)
    assert "observation" in msg
    Config(unsafe=Boxes(low=jnp.zeros((1, 4)), high=jnp.ones((1, 4))))  # the right width


def test_unsafe_of_an_unknown_kind():
    _raises("unsafe", "'a box'", "must be None, Boxes", unsafe="a box")


def test_replace_validates_again():
    cfg = Config(shield="backtrack", depth=3)
    with pytest.raises(ValueError, match=r"Config\.depth=-2"):
        cfg.replace(depth=-2)
    assert cfg.replace(depth=5).depth == 5


def test_paper_preset_is_the_published_dqn():
    h = Config(preset="paper").hyper()
    assert h.hidden == (36, 36)
    assert h.kernel_init == "glorot_uniform"  # Keras's default initialiser
    assert h.lr == 1e-3 and h.lr_end == 1e-3  # constant learning rate
    assert (h.optimizer, h.adam_eps) == ("keras_adam", 1e-7)
    assert h.gamma == 0.95
    assert h.buffer_size == 100_000
    # 20 distinct transitions per learning call, fitted one at a time
    assert (h.batch_size, h.gradient_steps, h.sample_distinct) == (1, 20, True)
    assert h.learn_on_terminal is False  # no learning on the step that ends an episode
    assert h.target_every == 0  # no target network
    assert h.double is False
    assert h.loss == "mse_outputs"  # Keras's MSE over both action outputs
    assert math.isinf(h.max_grad_norm)  # no clipping
    assert (h.eps_schedule, h.eps_decay, h.eps_start, h.eps_end) == ("exp", 0.995, 1.0, 0.01)
    assert h.learning_starts == 20
    assert h.train_every == 1
    assert h.terminal_reward == -1.0
    assert h.truncation_is_terminal is True
    assert Config().reward == "step"  # the baseline's reward; "cumulative" is the other


def test_batched_preset_is_the_published_network_with_one_batch_step():
    paper, h = Config(preset="paper").hyper(), Config(preset="batched").hyper()
    assert (h.batch_size, h.gradient_steps, h.sample_distinct) == (20, 1, False)
    assert (h.loss, h.optimizer, h.kernel_init, h.learn_on_terminal) == (
        "mse", "adam", "lecun_normal", True)
    same = ("hidden", "lr", "gamma", "buffer_size", "learning_starts", "target_every",
            "eps_schedule", "eps_decay", "terminal_reward", "truncation_is_terminal")
    assert all(getattr(h, f) == getattr(paper, f) for f in same)


def test_tuned_preset():
    h = Config(preset="tuned").hyper()
    assert h == Hyper(
        hidden=(64, 64), lr=2.3e-3, lr_end=0.0, gamma=0.99, buffer_size=50_000,
        batch_size=64, learning_starts=1_000, train_every=2, target_every=200, double=True,
        loss="huber", max_grad_norm=10.0, eps_start=1.0, eps_end=0.01,
        eps_schedule="linear", eps_decay=1.0, eps_steps=10_000, terminal_reward=None,
        truncation_is_terminal=False,
    )
    assert h != PRESET_HYPER["paper"]


@pytest.mark.parametrize("preset", ["paper", "batched", "tuned"])
def test_overrides_apply_and_leave_the_rest(preset):
    cfg = Config(preset=preset, lr=5e-4, hidden=[8, 8], gamma=0.9, terminal_reward=-5.0)
    h, base = cfg.hyper(), PRESET_HYPER[preset]
    assert (h.lr, h.hidden, h.gamma, h.terminal_reward) == (5e-4, (8, 8), 0.9, -5.0)
    unchanged = {"lr", "hidden", "gamma", "terminal_reward"}
    for f in dataclasses.fields(Hyper):
        if f.name not in unchanged:
            assert getattr(h, f.name) == getattr(base, f.name), f.name
    assert PRESET_HYPER[preset] == base  # the preset itself is not mutated
    assert Config(preset=preset).hyper() == base


def test_config_is_frozen():
    cfg = Config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.depth = 3
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.hyper().lr = 1.0


def test_to_dict_is_strict_json():
    boxes = Boxes(low=jnp.array([[-jnp.inf, -jnp.inf, 0.1, -1.0]]),
                  high=jnp.array([[jnp.inf, jnp.inf, 0.2, 1.0]]))
    cfg = Config(preset="paper", shield="backtrack", depth=4, unsafe=boxes, lr=5e-4)
    d = cfg.to_dict()
    text = json.dumps(d, allow_nan=False)  # no bare NaN/Infinity tokens
    back = json.loads(text)
    assert back == d
    assert back["shield"] == "backtrack" and back["depth"] == 4
    assert back["resolved"]["lr"] == 5e-4 and back["resolved"]["hidden"] == [36, 36]
    assert back["resolved"]["max_grad_norm"] == "inf"
    assert back["unsafe"]["boxes"]["low"][0][2] == pytest.approx(0.1)
    assert back["unsafe"]["boxes"]["low"][0][0] == "-inf"
