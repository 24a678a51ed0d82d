"""What a workdir holds: one JSON file that names the run, so a rerun resumes the same run.

Every resumable run (a PreCo training run's ``run.json``, an experiment's
``experiment.json``, a diagnosis's ``diagnose.json``) writes its identity on first use;
a later run in the same workdir must name the same one, or it is refused with one line
that says which field differs. Fields added to an identity after workdirs were written
take their ``defaults`` when an old file lacks them.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from typing import Any

from preco_jax import io

# Fields that name a run before its details: the one a refusal cites when several differ.
PRIMARY = ("experiment", "size", "seeds", "strategy", "seed")


class IdentityError(ValueError):
    """The workdir holds another run (or an unreadable identity); the message says which."""


_MISSING = object()  # a field one identity has and the other lacks (None is a value)


def flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested dicts as one dict of dotted keys: ``{"a": {"b": 1}}`` -> ``{"a.b": 1}``; an
    empty dict stays a value."""
    out = {}
    for k, v in d.items():
        if isinstance(v, Mapping) and v:
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def difference(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    """The dotted keys whose values differ between two identities, sorted."""
    a, b = flatten(io.to_jsonable(old)), flatten(io.to_jsonable(new))
    return sorted(k for k in set(a) | set(b) if a.get(k, _MISSING) != b.get(k, _MISSING))


def _with_defaults(old: dict[str, Any], defaults: dict[str, Any]) -> dict[str, Any]:
    """Flat ``old`` with each flat default whose field (or a part of it) it lacks."""

    def known(k: str) -> bool:
        return any(o == k or o.startswith(k + ".") or k.startswith(o + ".") for o in old)

    return {**{k: v for k, v in defaults.items() if not known(k)}, **old}


def claim(
    path: str,
    identity: Mapping[str, Any],
    defaults: Mapping[str, Any] | None = None,
    error: type[ValueError] = IdentityError,
    upgrade: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
) -> None:
    """Writes ``identity`` to ``path`` for a new run; else raises ``error`` (one line) unless
    the file there names the same run. ``defaults``: values of fields an older file may lack
    (nested like the identity: ``{"settings": {"new_field": 3}}`` fills only that field).
    ``upgrade``: the file's content as this version writes it, for a file of an older
    layout (the same run said another way)."""
    workdir = os.path.dirname(path) or "."
    if not os.path.exists(path):
        io.write_json(path, identity)
        return
    try:
        old = io.read_json(path)
    except (OSError, ValueError) as e:
        raise error(f"{path}: unreadable run description ({e})") from None
    if not isinstance(old, dict):
        raise error(f"{path}: unreadable run description (not a JSON object)")
    if upgrade is not None:
        old = upgrade(old)
    diff = difference(
        _with_defaults(flatten(old), flatten(io.to_jsonable(defaults or {}))), flatten(identity)
    )
    if not diff:
        if difference(old, identity):  # an older file, complete now
            io.write_json(path, identity)
        return
    a, b = flatten(io.to_jsonable(old)), flatten(io.to_jsonable(identity))
    # an empty dict on one side (no deviations) says less than the field it lacks
    k = min(
        diff,
        key=lambda d: (
            PRIMARY.index(d) if d in PRIMARY else len(PRIMARY),
            {} in (a.get(d), b.get(d)),
            d,
        ),
    )
    more = f" and {len(diff) - 1} more field(s)" if len(diff) > 1 else ""
    raise error(
        f"{workdir} holds a different run ({k}: {_show(a, k)} there, {_show(b, k)} now"
        f"{more}); use a new --workdir or the original settings"
    )


def _show(flat: dict[str, Any], key: str) -> str:
    return repr(flat[key]) if key in flat else "absent"
