"""Plain and oracle PreCo of every seed as lanes of one program (training/lanes.py)."""

import jax
import numpy as np
import pytest

from preco_jax import data, synthetic
from preco_jax.config import get_preset
from preco_jax.diagnostics import oracle
from preco_jax.model.preco import make_preco
from preco_jax.training import lanes
from preco_jax.training.train import TrainingError, load_params, train

PLAIN = make_preco(get_preset("tiny"))
TOLD = make_preco(oracle.oracle_config(PLAIN.config))
SEEDS = (0, 1)
KW = {"checkpoint_every": 2, "eval_every": 4, "log_every": 2, "log": lambda s: None}


@pytest.fixture(scope="module")
def splits():
    ds = synthetic.generate(synthetic.SyntheticConfig(num_episodes=40, episode_length=16), seed=2)
    other = synthetic.generate(
        synthetic.SyntheticConfig(num_episodes=30, episode_length=16), seed=5
    )
    return [data.split(ds, 0.1, seed=0), data.split(other, 0.1, seed=1)]


@pytest.fixture(scope="module")
def joint(splits, tmp_path_factory):
    workdir = str(tmp_path_factory.mktemp("lanes"))
    return workdir, lanes.train_plain_and_oracle(PLAIN, SEEDS, splits, workdir, 4, **KW)


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def test_each_lane_is_the_model_trained_apart(splits, joint, tmp_path):
    """The plain lanes end where the plain PreCo trained alone ends, the oracle lanes where
    the oracle trained alone on labelled actions ends; the label slots stay exactly zero."""
    _, result = joint
    assert result.lanes == ("plain/0", "plain/1", "oracle/0", "oracle/1")
    alone = train(
        PLAIN,
        [tr for tr, _ in splits],
        [te for _, te in splits],
        str(tmp_path / "plain"),
        4,
        seeds=SEEDS,
        **KW,
    )
    labelled = [tuple(oracle.with_label(d) for d in pair) for pair in splits]
    told = train(
        TOLD,
        [tr for tr, _ in labelled],
        [te for _, te in labelled],
        str(tmp_path / "oracle"),
        4,
        seeds=SEEDS,
        **KW,
    )
    for i in range(len(SEEDS)):
        lane = result.seed_params(i)
        kernel = np.asarray(lane["net"]["control_embed"]["hidden_0"]["kernel"])
        assert kernel.shape[0] == PLAIN.config.action_size + 3
        assert np.all(kernel[-3:] == 0)
        stripped = lanes.plain_params(lane)
        for x, y in zip(_leaves(stripped), _leaves(alone.seed_params(i)), strict=True):
            np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
        for x, y in zip(
            _leaves(result.seed_params(len(SEEDS) + i)), _leaves(told.seed_params(i)), strict=True
        ):
            np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
    # The lanes' test losses are the separately trained models' (the plain one pair by pair).
    lane_loss = [r["loss"] for r in result.test_metrics]
    np.testing.assert_allclose(lane_loss[:2], [r["loss"] for r in alone.test_metrics], rtol=1e-5)
    np.testing.assert_allclose(lane_loss[2:], [r["loss"] for r in told.test_metrics], rtol=1e-5)
    # Two models of one seed differ (the label is an input the oracle uses).
    other = result.seed_params(3)["net"]["corrector"]
    assert not all(
        np.allclose(x, y)
        for x, y in zip(_leaves(stripped["net"]["corrector"]), _leaves(other), strict=True)
    )


def test_a_resumed_lanes_run_is_the_uninterrupted_one_bitwise(splits, joint, tmp_path):
    workdir, result = joint
    d = str(tmp_path / "resumed")
    lanes.train_plain_and_oracle(PLAIN, SEEDS, splits, d, 2, **KW)
    resumed = lanes.train_plain_and_oracle(PLAIN, SEEDS, splits, d, 4, **KW)
    for x, y in zip(_leaves(resumed.params), _leaves(result.params), strict=True):
        np.testing.assert_array_equal(x, y)
    # Loading names the lane; the plain lane loads as params of the plain model.
    params, step = lanes.load_lane(PLAIN, workdir, "plain", 1)
    assert step == 4
    for x, y in zip(
        _leaves(params), _leaves(lanes.plain_params(result.seed_params(1))), strict=True
    ):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(
        _leaves(lanes.load_lane(PLAIN, workdir, "oracle", 0)[0])[0],
        _leaves(result.seed_params(2))[0],
    )
    with pytest.raises(TrainingError, match=r"trains lanes .*not 'plain/7'"):
        load_params(TOLD, workdir, lane="plain/7")
    with pytest.raises(TrainingError, match="lanes must be 2 distinct names"):
        train(TOLD, splits[0][0], splits[0][1], d, 4, seeds=(0, 0), lanes=("a", "a"))


def test_pad_and_strip_are_inverse_and_the_padded_model_is_the_same_function(splits):
    params = PLAIN.init(jax.random.PRNGKey(3))
    padded = lanes.pad_params(params)
    for x, y in zip(_leaves(lanes.plain_params(padded)), _leaves(params), strict=True):
        np.testing.assert_array_equal(x, y)
    train_ds = splits[0][0]
    xs, us = train_ds.observations[0], train_ds.actions[0]
    h_c, _ = PLAIN.filter(params, xs, us)
    h_c2, _ = TOLD.filter(padded, xs, lanes.with_empty_label(train_ds).actions[0])
    np.testing.assert_allclose(np.asarray(h_c2), np.asarray(h_c), rtol=1e-6, atol=1e-6)
