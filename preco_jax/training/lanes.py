"""The plain PreCo and the oracle PreCo (told the shape) of every seed as lanes of one program.

The oracle (``diagnostics/oracle.py``) is the plain model with a one-hot of the shape
appended to every action, so the two differ only in the width of the control embedding's
first layer. One program trains both: every lane is an oracle-shaped model on actions of
``A + C`` values.

  plain lane   actions ``[.., A + C]`` with zeros in the C label slots; params = the plain
               model's init from the seed (exactly what training it alone starts from)
               with C zero rows appended to the control embedding's first kernel and
               identity statistics (mean 0, std 1) for the slots.
  oracle lane  actions with the one-hot label; params = the oracle model's init.

A zero input adds nothing to the forward pass and its kernel rows get an exactly zero
gradient, so Adam (zero moments, zero update) and the global-norm clip leave them at
zero: a plain lane computes the plain model, up to the rounding of a wider matmul. Both
lanes of a seed share its data-order key, so they see the same batches, as the two
programs trained apart did. ``plain_params`` strips the slots for the plain ``PreCo``.

Lane order: ``plain/<s>`` for every seed, then ``oracle/<s>`` for every seed.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import numpy as np

from preco_jax import data as data_lib
from preco_jax.diagnostics import oracle as oracle_lib
from preco_jax.model.preco import Params, PreCo, compute_normalizer

MODELS = ("plain", "oracle")


def lane_name(model: str, seed: int) -> str:
    """``"plain/0"``, ``"oracle/2"``: a lane's name in the workdir and its metrics."""
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, got {model!r}")
    return f"{model}/{seed}"


def lane_names(seeds: Sequence[int]) -> list[str]:
    """Every lane of ``seeds``, in program order."""
    return [lane_name(m, s) for m in MODELS for s in seeds]


def with_empty_label(
    ds: data_lib.Dataset, num_classes: int = data_lib.NUM_SHAPE_CLASSES
) -> data_lib.Dataset:
    """``ds`` with C zero label slots appended to every action: ``[N, T, A + C]``."""
    zeros = np.zeros((*ds.actions.shape[:2], num_classes), ds.actions.dtype)
    meta = {**ds.meta, "oracle": "zero label slots appended to the actions (plain lane)"}
    return dataclasses.replace(ds, actions=np.concatenate([ds.actions, zeros], -1), meta=meta)


def _resize_label_slots(params: Params, num_classes: int, add: bool) -> Params:
    """``params`` with C label slots added to (``add``) or removed from the control
    embedding's first kernel (zero rows) and the action statistics (mean 0, std 1)."""
    net = jax.tree.map(np.asarray, params["net"])
    layer = "hidden_0" if "hidden_0" in net["control_embed"] else "out"
    kernel = net["control_embed"][layer]["kernel"]  # [A, hidden]
    nz = {k: np.asarray(v) for k, v in params["normalizer"].items()}
    if add:
        kernel = np.concatenate([kernel, np.zeros((num_classes, kernel.shape[1]), kernel.dtype)])
        for k, fill in (("act_mean", 0.0), ("act_std", 1.0)):
            nz[k] = np.concatenate([nz[k], np.full(num_classes, fill, nz[k].dtype)])
    else:
        kernel = kernel[:-num_classes]
        nz["act_mean"], nz["act_std"] = nz["act_mean"][:-num_classes], nz["act_std"][:-num_classes]
    embed = {**net["control_embed"], layer: {**net["control_embed"][layer], "kernel": kernel}}
    return {**params, "net": {**net, "control_embed": embed}, "normalizer": nz}


def pad_params(params: Params, num_classes: int = data_lib.NUM_SHAPE_CLASSES) -> Params:
    """Plain params -> the oracle-shaped params of the same function (module docstring)."""
    return _resize_label_slots(params, num_classes, add=True)


def plain_params(params: Params, num_classes: int = data_lib.NUM_SHAPE_CLASSES) -> Params:
    """A plain lane's params -> the plain model's (the label slots removed)."""
    return _resize_label_slots(params, num_classes, add=False)


def lane_data(splits: Sequence[tuple[data_lib.Dataset, data_lib.Dataset]]):
    """Per seed ``(train, test)`` -> per lane ``(train, test)`` in program order."""
    plain = [tuple(with_empty_label(d) for d in pair) for pair in splits]
    told = [tuple(oracle_lib.with_label(d) for d in pair) for pair in splits]
    return plain + told


def initial_params(
    plain: PreCo, told: PreCo, seeds: Sequence[int], lane_train: Sequence[data_lib.Dataset]
) -> list[Params]:
    """Every lane's params of step 0 (``lane_train``: each lane's training split, in
    ``lane_data`` order): each model's init from its seed's init key, with the normaliser
    of the lane's training split (a plain lane's label slots get mean 0, std 1 there, as
    constant channels do, so its plain model starts from the first A of them)."""
    from preco_jax.training.program import init_keys, jitted_init

    out = []
    for i, (s, train_ds) in enumerate(zip([*seeds, *seeds], lane_train, strict=True)):
        k_init, _ = init_keys(s)
        nz = compute_normalizer(train_ds.observations, train_ds.actions)
        if i < len(seeds):
            a = plain.config.action_size
            nz = {**nz, "act_mean": nz["act_mean"][:a], "act_std": nz["act_std"][:a]}
            out.append(pad_params(jax.device_get(jitted_init(plain)(k_init, nz))))
        else:
            out.append(jax.device_get(jitted_init(told)(k_init, nz)))
    return out


def train_plain_and_oracle(
    plain: PreCo,
    seeds: Sequence[int],
    splits: Sequence[tuple[data_lib.Dataset, data_lib.Dataset]],
    workdir: str,
    num_steps: int,
    **train_kw,
):
    """Trains (or resumes) the plain and the oracle PreCo of every seed as one program in
    ``workdir``; ``splits``: per seed ``(train, test)`` of the plain data. ``train_kw`` go
    to ``train.train``. Returns its ``TrainResult`` (lanes in ``lane_names`` order)."""
    from preco_jax.model.preco import make_preco
    from preco_jax.training.train import train

    told = make_preco(oracle_lib.oracle_config(plain.config))
    trains, tests = zip(*lane_data(splits), strict=True)
    return train(
        told,
        list(trains),
        list(tests),
        workdir,
        num_steps,
        seeds=[*seeds, *seeds],
        lanes=lane_names(seeds),
        init_params=initial_params(plain, told, seeds, trains),
        **train_kw,
    )


def export_final(plain: PreCo, workdir: str) -> str:
    """``train.export_final`` of a finished ``train_plain_and_oracle`` workdir."""
    from preco_jax.model.preco import make_preco
    from preco_jax.training.train import export_final as export

    return export(make_preco(oracle_lib.oracle_config(plain.config)), workdir)


def load_lane(plain: PreCo, workdir: str, model: str, seed: int) -> tuple[Params, int]:
    """``(params, step)`` of one lane of a ``train_plain_and_oracle`` workdir, as params of
    ``plain`` (model ``"plain"``) or of its oracle (``"oracle"``)."""
    from preco_jax.model.preco import make_preco
    from preco_jax.training.train import load_params

    told = make_preco(oracle_lib.oracle_config(plain.config))
    params, step = load_params(told, workdir, lane=lane_name(model, seed))
    return (plain_params(params) if model == "plain" else params), step
