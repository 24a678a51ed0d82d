"""Planning to find out (paper Section 5): a diagnostic's shape entropy as the MPC cost, and
the shape accuracy a closed loop reaches.

A trained diagnostic (``diagnostics/probes.py``, kind ``diagnostic``) reads the shape off a
PreCo state through its head; ``shape_entropy_cost`` charges each planned step the entropy
of that reading, ``C(h_{t+1}, u_t) = H(softmax(g(h_{t+1})))``, so the planner seeks the
actions after which the diagnostic is sure. The planner's states are predicted ones
(``h_{t+1} = Pred(h_t, u_t)``, no observation yet): a diagnostic trained on ``predicted``
states reads them in its own distribution, one trained on corrected states reads them
shifted. Its inputs must be standardised with one mean and std for every step
(``standardise = "global"``): per-window statistics need each step's grasp phase, which a
plan's future steps do not have.

The diagnostic's weights are constants of the compiled plan, not an argument of it: a
diagnostic reads one PreCo's states, so new model weights would need a new diagnostic.

``identification`` scores executed episodes: the diagnostic's shape CE and accuracy at each
step of the filtered (corrected or predicted, as it was trained) states of what the hand
sensed, e.g. a plan's episodes against the scripted grasp on the same targets.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from preco_jax import data as data_lib
from preco_jax.control import objectives
from preco_jax.diagnostics import probes as probes_lib


def shape_logits(probe: probes_lib.Probe, probe_params):
    """``logits(params, h [S]) -> [C]``: the diagnostic's shape logits of one PreCo state
    (``params``, the PreCo's, are unused: ``h`` already is its state). ValueError for
    another kind of probe or per-window statistics."""
    if probe.kind != "diagnostic":
        raise ValueError(f"planning through a probe needs the diagnostic, got {probe.kind!r}")
    if np.ndim(probe_params["frozen"]["feat_mean"]) != 1:
        raise ValueError(
            "the diagnostic standardises per window, which needs each step's grasp phase; "
            "plan with one diagnosed under probe_standardise=global"
        )
    config = probe.config

    def logits(params, h):
        del params
        return probes_lib.read_state(probe_params, config, h)["logits"]

    return logits


def shape_entropy_cost(
    probe: probes_lib.Probe, probe_params, state_penalty: float = 0.0
) -> objectives.Cost:
    """The MPC cost ``H(softmax(g(h)))`` in nats (module docstring), plus ``state_penalty``
    times the mean square of the diagnostic's standardised input ``z(h)``: entropy alone
    rewards states far outside the diagnostic's training data, where its logits saturate
    whatever the shape; the penalty keeps the plan where ``z`` has unit scale."""
    entropy = objectives.make_min_class_entropy(shape_logits(probe, probe_params))
    if state_penalty < 0:
        raise ValueError(f"state_penalty must be >= 0, got {state_penalty}")
    if state_penalty == 0:
        return entropy
    frozen, state = probe_params["frozen"], probe.config.state

    def spread(params, h, u):
        del params, u
        f = probes_lib.select_state(h, h, state)
        return jnp.mean(((f - frozen["feat_mean"]) / frozen["feat_std"]) ** 2)

    return objectives.add([entropy, spread], [1.0, state_penalty])


def identification(probe: probes_lib.Probe, probe_params, ds: data_lib.Dataset) -> dict:
    """The diagnostic on ``ds``'s episodes: ``{"ce": [N, T], "correct": [N, T]}`` (nats;
    1.0 where the most likely shape is the episode's), from its whole filtered episode."""
    if np.ndim(probe_params["frozen"]["feat_mean"]) != 1 and "phase" not in ds.labels:
        raise ValueError("the diagnostic standardises per window; the episodes have no phases")
    if ds.num_episodes == 0:
        raise ValueError("identification: no episodes")
    out = probes_lib.make_eval_fn(probe)(probe_params, ds)
    return {"ce": out["ce"], "correct": out["correct"]}


def compare(plan: dict, reference: dict, steps) -> dict:
    """Per step of ``steps``: mean shape accuracy and CE over episodes of ``plan`` and
    ``reference`` (``identification``'s outputs on the same targets, episode for episode),
    and the fraction of targets whose CE the plan made lower."""
    n = plan["ce"].shape[0]
    if n == 0:
        raise ValueError("compare: no episodes")
    if reference["ce"].shape[0] != n:
        raise ValueError(f"{n} planned episodes but {reference['ce'].shape[0]} references")
    rows = []
    for t in steps:
        rows.append(
            {
                "step": int(t),
                "plan_accuracy": float(plan["correct"][:, t].mean()),
                "reference_accuracy": float(reference["correct"][:, t].mean()),
                "plan_ce": float(plan["ce"][:, t].mean()),
                "reference_ce": float(reference["ce"][:, t].mean()),
                "plan_lower_ce": float(np.mean(plan["ce"][:, t] < reference["ce"][:, t])),
            }
        )
    return {"num_episodes": int(n), "by_step": rows}
