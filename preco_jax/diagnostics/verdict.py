"""The Fig. 4 headline in words: does a run's window after the first grasp support the
paper's claim that the PreCo state remembers the shape (``headline_verdict``)?

Reads the window summaries of ``evaluation.py``; P(baseline better) has its one
definition there.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from preco_jax.diagnostics.evaluation import P_BETTER, SHORT_NAMES, chance_levels
from preco_jax.diagnostics.windows import WINDOWS

VERDICT_BASELINES = ("mlp", "randlstm")
VERDICT_WORDS = {
    "supports": "supports the paper's claim",
    "contradicts": "contradicts the paper's claim",
    "inconclusive": "is inconclusive about the paper's claim",
    "not_held": "cannot test the paper's claim",
}
# Windows the claim is read in; ``closed`` is the gate's (``grip_gate``), not a claim's.
VERDICT_WINDOWS = ("rest", "release")
_CHANCE_TOL = 1e-6  # float32 CE of an exactly uniform output rounds to ln C within this


def _ci(v: Mapping, key: str, what: str) -> tuple[float, float, float]:
    vals = tuple(v.get(q) for q in (key, "lo", "hi"))
    if any(x is None or not math.isfinite(x) for x in vals):
        raise ValueError(f"headline_verdict: {what} is not finite ({vals}); evaluate again")
    return vals


def _control_p(control: Mapping | None, kind: str) -> float | None:
    """The control window's P(baseline better) of ``kind``, when it has episodes."""
    if not control or not control.get("num_episodes"):
        return None
    p = (control.get("prob_better") or {}).get(kind, {}).get("p")
    return p if p is not None and math.isfinite(p) else None


def _fmt_ci(c: tuple[float, float, float]) -> str:
    return f"{c[0]:.3f} [{c[1]:.3f}, {c[2]:.3f}]"


# How the verdict names each window's steps: (plural noun, "in the steps where ...").
_WINDOW_WORDS = {
    "rest": ("open-hand steps", "the hand is open again after a grasp"),
    "release": ("release steps", "the hand is opening after a grasp (fingers still moving)"),
}


def grip_gate(closed: Mapping | None, num_classes: int = 3, chance: float | None = None) -> dict:
    """Does the PreCo state hold the shape while the hand grips it? Read before the memory
    question: a state that does not hold what the sensors show cannot be expected to keep
    it once they stop showing it.

    ``closed``: ``window_summary`` of the closed steps (``summary["windows"]["closed"]``).
    Returns ``code``: ``holds`` (the diagnostic's 95% CI of the median episode CE lies
    below chance and not entirely above the MLP's: it reads the shape about as well as
    the memoryless reader of the sensors, its lower bound in the paper), ``not_held``
    (at chance, or the MLP's CI entirely below the diagnostic's), ``no_steps``; and a
    ``sentence`` with the numbers.
    """
    if not closed or not closed.get("num_episodes") or not closed.get("median_ce"):
        return {
            "code": "no_steps",
            "sentence": "No test episode has closed steps: the grip gate is not measured.",
        }
    med = closed["median_ce"]
    d = _ci(med["diagnostic"], "median", "closed-window diagnostic median CE")
    m = _ci(med["mlp"], "median", "closed-window MLP median CE")
    chance = chance_levels(num_classes)["ce"] if chance is None else chance
    at_chance = d[2] >= chance - _CHANCE_TOL
    below_mlp = m[2] < d[1]
    code = "not_held" if at_chance or below_mlp else "holds"
    nums = (
        f"median episode CE at closed steps over {closed['num_episodes']} test episodes, "
        f"diagnostic {_fmt_ci(d)} vs MLP {_fmt_ci(m)} nats, chance {chance:.3f}"
    )
    if code == "holds":
        sentence = f"The PreCo state holds the shape while the hand grips it ({nums})."
    else:
        why = (
            "is at chance"
            if at_chance
            else "reads it clearly worse than the MLP on the raw sensors"
        )
        sentence = (
            f"The PreCo state does not hold the shape while the hand grips it: the "
            f"diagnostic {why} ({nums})."
        )
    return {"code": code, "diagnostic": d, "mlp": m, "sentence": sentence}


def headline_verdict(
    open_exact: Mapping,
    num_classes: int = 3,
    window: str = "rest",
    control: Mapping | None = None,
    gate: Mapping | None = None,
    chance: float | None = None,
) -> dict:
    """Whether a run's steps of one window support the paper's Fig. 4 claim, in words.

    The claim: once the hand is open again after a grasp (no touch), the diagnostic reading
    the frozen PreCo states still knows the shape, where the memoryless MLP (lower bound)
    and the RandLSTM cannot; the end-to-end LSTM is the upper bound. Per baseline in
    ``VERDICT_BASELINES`` the comparison is ``diagnostic_better`` when the diagnostic's 95%
    CI of the median episode CE lies entirely below the baseline's and the band of
    P(baseline better) entirely below 1/2, ``baseline_better`` for the mirror image, else
    ``unclear``. The diagnostic is at chance when its CI reaches ``chance`` (default ``ln
    C``; the summaries pass the test split's class entropy, ``evaluation.summarize``).

    Near chance every probe's output barely depends on the episode, so which probe has the
    lower CE is often set by the probes' class priors alone. ``control``, the same summary
    over the open steps before any contact (``windows.before_grasp_mask``), where no probe
    can know the shape, gives that prior ordering: a comparison counts only when the band
    of P(baseline better) also excludes the control's P on the same side (the ordering has
    moved since before contact); otherwise it is ``prior`` and decides nothing.

    Args:
      open_exact: ``window_summary``'s dict of that window (``summary["windows"][window]``;
        ``summary["open_exact"]`` for the rest window).
      num_classes: C, the number of balanced shape classes.
      window: ``rest`` (the claim's own window) or ``release``, where the joint positions
        still carry some of the shape for a memoryless reader; names the steps in the text.
      control: ``summary["control"]``, or None (old summaries) for no prior check.
      gate: ``grip_gate``'s result, or None: when the state does not hold the shape even
        while the hand grips it, an inconclusive comparison is ``not_held`` and says so.
    Returns:
      ``chance`` (ln C, nats); ``code``: ``supports`` (diagnostic better than both and below
      chance), ``contradicts`` (a baseline better than the diagnostic), ``not_held`` (the
      gate failed and nothing here is clear), ``inconclusive`` or ``no_open_steps``; ``diagnostic_at_chance``; ``comparisons[kind]``: ``diagnostic_better``,
      ``baseline_better``, ``unclear`` or ``prior`` (``lstm`` too when present, never
      ``prior``); ``criterion``: what result would support the paper; ``sentence``:
      whether this run does, with its numbers.
    """
    if window not in _WINDOW_WORDS:
        raise ValueError(f"headline_verdict: window {window!r} is not one of {WINDOWS}")
    steps_noun, where = _WINDOW_WORDS[window]
    if chance is None:
        chance = chance_levels(num_classes)["ce"]
        c_txt = f"ln {num_classes} = {chance:.3f} nats"
    else:  # the test split's class entropy: the floor of a reader that knows only the priors
        c_txt = f"the test split's class entropy, {chance:.4f} nats"
    criterion = (
        f"Chance is {c_txt} (a uniform guess over {num_classes} balanced shapes). The paper's "
        f"claim is supported when, in the steps where {where}, "
        "the diagnostic's median cross-entropy is below chance and below both the MLP's "
        "(memoryless lower bound) and the RandLSTM's, with 95% CIs that do not overlap and "
        f"the 95% band of {P_BETTER} below 0.5; the end-to-end LSTM is the upper bound and may be lower still. "
        f"A comparison counts only when that band also excludes {P_BETTER} over the open steps "
        "before any contact, where no probe can know the shape and only the probes' priors order them."
    )
    out = {"chance": chance, "criterion": criterion, "comparisons": {}, "window": window}
    n_ep = int(open_exact.get("num_episodes", 0))
    med = open_exact.get("median_ce", {})
    if n_ep == 0 or not med:
        return {
            **out,
            "code": "no_open_steps",
            "diagnostic_at_chance": None,
            "sentence": f"No test episode has {steps_noun} after a grasp, so this run "
            "cannot test the claim there.",
        }
    missing = [k for k in ("diagnostic", *VERDICT_BASELINES) if k not in med]
    if missing:
        raise ValueError(f"headline_verdict: no open-phase CE for {', '.join(missing)}")
    pbs = open_exact.get("prob_better", {})
    d = _ci(med["diagnostic"], "median", "diagnostic median CE")
    at_chance = d[2] >= chance - _CHANCE_TOL
    parts, priors = [], []
    for k in (*VERDICT_BASELINES, "lstm"):
        if k not in med:
            continue
        b = _ci(med[k], "median", f"{k} median CE")
        p = _ci(pbs[k], "p", f"{P_BETTER} of {k}") if k in pbs else None
        if d[2] < b[1] and (p is None or p[2] < 0.5):
            out["comparisons"][k] = "diagnostic_better"
        elif b[2] < d[1] and (p is None or p[1] > 0.5):
            out["comparisons"][k] = "baseline_better"
        else:
            out["comparisons"][k] = "unclear"
        cp = _control_p(control, k) if k in VERDICT_BASELINES else None  # LSTM: reported only
        if (
            p is not None
            and cp is not None
            and (
                (out["comparisons"][k] == "diagnostic_better" and not p[2] < cp)
                or (out["comparisons"][k] == "baseline_better" and not p[1] > cp)
            )
        ):
            out["comparisons"][k] = "prior"
            priors.append(f"{SHORT_NAMES.get(k, k)} {cp:.3f}")
        role = " (upper bound)" if k == "lstm" else ""
        parts.append(
            f"{SHORT_NAMES.get(k, k)}{role} {_fmt_ci(b)}"
            + (f", {P_BETTER} {_fmt_ci(p)}" if p is not None else "")
        )
    comp = [out["comparisons"][k] for k in VERDICT_BASELINES]
    if any(c == "baseline_better" for c in comp):
        code = "contradicts"
    elif all(c == "diagnostic_better" for c in comp) and not at_chance:
        code = "supports"
    else:
        code = "inconclusive"

    def names(kinds):
        return " and the ".join(SHORT_NAMES[k] for k in kinds)

    if code == "supports":
        why = f"the diagnostic is below chance and clearly below the {names(VERDICT_BASELINES)}"
    elif code == "contradicts":
        better = [k for k in VERDICT_BASELINES if out["comparisons"][k] == "baseline_better"]
        verb = "reads" if len(better) == 1 else "read"
        why = f"the {names(better)}, without the PreCo states, {verb} the shape better"
    else:
        unclear = [k for k in VERDICT_BASELINES if out["comparisons"][k] == "unclear"]
        prior = [k for k in VERDICT_BASELINES if out["comparisons"][k] == "prior"]
        reasons = []
        if unclear:
            reasons.append(
                f"the diagnostic is not clearly below the {names(unclear)} (the CIs "
                f"overlap or the band of {P_BETTER} reaches 0.5)"
            )
        if prior:
            reasons.append(
                f"its difference from the {names(prior)} is no larger than before any contact"
            )
        why = "; ".join(reasons) or (
            f"the diagnostic is below the {names(VERDICT_BASELINES)} but not below chance"
        )
    if priors:
        why += (
            f" (before any contact, where no probe can know the shape, {P_BETTER} is "
            f"already {', '.join(priors)}: the probes' priors give that ordering, not a "
            "memory)"
        )
    if at_chance:
        why += (
            f"; the diagnostic is at chance (its CI reaches {c_txt}): it carries no shape "
            "information in these steps"
        )
    if code == "inconclusive" and gate is not None and gate.get("code") == "not_held":
        code = "not_held"
        held = gate["sentence"][0].lower() + gate["sentence"][1:-1]
        why = f"{held}, so it cannot be expected to keep the shape here ({why})"
    lead = "This run" if window == "rest" else f"In the {window} window, this run"
    sentence = (
        f"{lead} {VERDICT_WORDS[code]}: {why}. "
        f"Median over {n_ep} test episodes ({open_exact.get('num_steps', 0)} {steps_noun}) "
        f"of each episode's mean CE, nats [95% CI]: diagnostic {_fmt_ci(d)}; "
        + "; ".join(parts)
        + "."
    )
    return {
        **out,
        "code": code,
        "diagnostic_at_chance": bool(at_chance),
        "sentence": sentence,
        **({"gate": gate} if gate is not None else {}),
    }


def with_sensitivity(v: dict, sens: Mapping, alpha: float = 0.05) -> dict:
    """Verdict ``v`` (``headline_verdict``) with the diagnostic's positive control on the same
    window (``Sensitivity.to_json``) said in its terms: at chance, "no memory code larger
    than MDE nats"; else what the control found. Adds ``sensitivity`` (the phrase)."""
    from preco_jax.diagnostics.sensitivity import describe

    if (
        v.get("diagnostic_at_chance")
        and sens.get("mde") is not None
        and sens["base_p_detect"] < 1 - alpha
    ):
        phrase = (
            f"no memory code larger than {sens['mde']:.3f} nats is in the PreCo state "
            f"here (the weakest planted code the diagnostic read: {sens['mde_strength']:g} sd)"
        )
    else:
        phrase = f"the diagnostic's positive control: {describe(sens, alpha)}"
    return {**v, "sensitivity": phrase, "sentence": f"{v['sentence']} Sensitivity: {phrase}."}
