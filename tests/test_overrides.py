"""The one override language: typed leaves of nested frozen configs, and clear refusals."""

import dataclasses

import pytest

from preco_jax import overrides
from preco_jax.active import sizes as active_sizes
from preco_jax.config import ConfigError, PreCoConfig, get_preset
from preco_jax.passive import sizes


@dataclasses.dataclass(frozen=True)
class _Inner:
    width: int = 4
    classes: tuple[int, ...] = (0, 1, 2)

    def __post_init__(self):
        if self.width < 1:
            raise ValueError(f"width must be >= 1, got {self.width}")


@dataclasses.dataclass(frozen=True)
class _Outer:
    inner: _Inner = _Inner()
    steps: int = 10
    rate: float | None = 0.5


def test_flat_overrides_are_typed_by_field():
    got = overrides.apply(
        get_preset("tiny"),
        [
            "batch_size=4",
            "grad_clip_norm=none",
            "remat=False",
            "adam_learning_rate=1e-3",
            "activation=tanh",
            "min_stddev=2",
        ],
    )
    assert isinstance(got, PreCoConfig) and hash(got) == hash(dataclasses.replace(got))
    assert (got.batch_size, got.grad_clip_norm, got.remat) == (4, None, False)
    assert (got.adam_learning_rate, got.activation, got.min_stddev) == (1e-3, "tanh", 2.0)
    assert type(got.batch_size) is int and type(got.min_stddev) is float
    assert get_preset("tiny").batch_size == 8  # the preset is untouched


def test_a_nested_leaf_is_set_and_the_rest_kept():
    base = _Outer()
    got = overrides.apply(base, ["inner.width=7", "inner.classes=2,0", "rate=none"])
    assert got == _Outer(inner=_Inner(width=7, classes=(2, 0)), steps=10, rate=None)
    assert base.inner.width == 4
    assert overrides.changed(base, got) == {
        "inner.width": 7,
        "inner.classes": (2, 0),
        "rate": None,
    }
    assert overrides.leaves(got) == {
        "inner.width": 7,
        "inner.classes": (2, 0),
        "steps": 10,
        "rate": None,
    }
    assert overrides.changed(base, overrides.apply(base, ["steps=10"])) == {}  # same value


@pytest.mark.parametrize(
    "items, message",
    [
        (["steps=1.5"], "steps='1.5': not a valid int"),
        (["rate=nan"], "rate='nan': not a valid float"),
        (["inner.widht=3"], "inner.widht: _Inner has no field 'widht'; did you mean width?"),
        (["width=3"], "width: _Outer has no field 'width'; did you mean inner.width?"),
        (["inner=3"], "inner: a group of fields; set one of classes, width"),
        (["steps.x=3"], "steps.x: steps is a value, not a group of fields"),
        (["inner.width=0"], "inner.width: width must be >= 1, got 0"),
        (["steps=1", "steps=2"], "steps: given twice"),
        (["steps"], "'steps': expected PATH=VALUE"),
    ],
)
def test_a_bad_override_is_one_line_naming_the_path(items, message):
    with pytest.raises(ConfigError) as e:
        overrides.apply(_Outer(), items)
    assert str(e.value) == message


def test_a_fixed_path_is_refused_with_its_reason():
    with pytest.raises(ConfigError, match=r"inner\.width: cannot be changed .*\(the rig\)"):
        overrides.apply(_Outer(), ["inner.width=3"], {"inner.width": "the rig"})


def test_passive_sizes_nest_their_model_and_resolve_deviations():
    dev = overrides.typed(
        sizes.get_size("medium"),
        {"preco.num_overshoot_steps": "30", "preco_steps": " 6000", "probe_lr": "3e-4"},
    )
    size = sizes.resolve("medium", dev)
    assert sizes.resolve("small", {"preco_eval_every": 300}).preco_eval_every == 300
    assert size.preco_steps == 6000 and size.preco_config().num_overshoot_steps == 30
    assert size.preco_config().preco_hidden_size == 64  # the size's own model changes stay
    assert sizes.SIZES["medium"].preco.num_overshoot_steps == 10  # the table is untouched
    assert sizes.describe_deviations("medium", {"preco.num_overshoot_steps": 30}) == [
        "preco.num_overshoot_steps = 30 (size `medium`: 10)"
    ]
    for dev, why in [
        ({"preco_steps": 0}, "preco_steps: must be >= 1"),
        ({"test_fraction": 1.0}, "test_fraction"),
        ({"preco.num_overshoot_steps": 0}, "num_overshoot_steps must be >= 1"),
        ({"preco.scan_unroll": 4}, "--scan_unroll"),
        ({"preco.observation_size": 10}, "cannot be changed"),
        ({"preco_eval_every": 225}, "preco_eval_every: must be a multiple of preco_chunk=150"),
    ]:
        with pytest.raises(ConfigError, match=why):
            sizes.resolve("small", dev)


def test_an_old_deviation_name_gets_its_model_prefix():
    assert sizes.upgrade_deviations({"overshoot_starts": 20, "preco_steps": 5}) == {
        "preco.overshoot_starts": 20,
        "preco_steps": 5,
    }


def test_an_active_override_is_checked_by_building_the_strategies():
    size = active_sizes.resolve("smoke", {"planner.horizon": 5})
    assert size.active_config("axent").actors.planner.horizon == 5
    with pytest.raises(ConfigError, match=r"planner\.horizon: need horizon, action_size >= 1"):
        active_sizes.resolve("smoke", {"planner.horizon": 0})
    with pytest.raises(ConfigError, match=r"planner\.action_size: cannot be changed"):
        active_sizes.resolve("smoke", {"planner.action_size": 4})
    with pytest.raises(ConfigError, match="num_actors: must be >= 1"):
        active_sizes.resolve("smoke", {"num_actors": 0})


def test_an_active_run_json_of_the_flat_planner_layout_is_the_same_run():
    from preco_jax.active import run

    info = run.run_info(active_sizes.resolve("smoke").active_config("axent"), 0)
    old = {**info, "config": {**info["config"], "actors": dict(info["config"]["actors"])}}
    planner = old["config"]["actors"].pop("planner")
    old["config"]["actors"].update(
        {k: planner[k] for k in ("horizon", "iterations", "learning_rate")}
    )
    assert run.upgrade_info(old) == info
    assert run.config_from_info(old) == active_sizes.resolve("smoke").active_config("axent")
    assert run.upgrade_info(info) is info  # the current layout is left alone
