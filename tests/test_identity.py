"""A workdir's identity: written once, a rerun of another run refused naming the field."""

import json

import pytest

from preco_jax import identity


def test_a_new_run_writes_its_identity_and_the_same_run_resumes(tmp_path):
    path = str(tmp_path / "experiment.json")
    spec = {"size": "small", "seeds": [0, 1], "preco": {"hidden": 32}}
    identity.claim(path, spec)
    assert json.load(open(path)) == spec
    identity.claim(path, json.loads(json.dumps(spec)))  # the same run: accepted


def test_another_run_is_refused_naming_the_size_before_its_details(tmp_path):
    path = str(tmp_path / "experiment.json")
    identity.claim(path, {"size": "smoke", "seeds": [0], "steps": 10, "preco": {"hidden": 8}})
    with pytest.raises(
        identity.IdentityError,
        match=r"holds a different run \(size: 'smoke' there, 'small' now and 2 more",
    ) as e:
        identity.claim(path, {"size": "small", "seeds": [0], "steps": 99, "preco": {"hidden": 32}})
    assert "\n" not in str(e.value) and isinstance(e.value, ValueError)
    with pytest.raises(identity.IdentityError, match=r"\(preco\.hidden: 8 there, 9 now\)"):
        identity.claim(path, {"size": "smoke", "seeds": [0], "steps": 10, "preco": {"hidden": 9}})
    assert json.load(open(path))["size"] == "smoke"  # a refusal never rewrites the file


def test_an_older_file_takes_the_defaults_of_later_fields_and_is_completed(tmp_path):
    path = str(tmp_path / "experiment.json")
    identity.claim(path, {"size": "paper", "seeds": [0]})
    new = {"size": "paper", "seeds": [0], "eval_episodes": 5000}
    with pytest.raises(identity.IdentityError, match="eval_episodes: absent there, 5000 now"):
        identity.claim(path, new)
    identity.claim(path, new, defaults={"eval_episodes": 5000})
    assert json.load(open(path)) == new
    with pytest.raises(identity.IdentityError, match="eval_episodes: 5000 there, 0 now"):
        identity.claim(path, {**new, "eval_episodes": 0}, defaults={"eval_episodes": 0})


def test_nested_defaults_fill_only_the_field_an_older_file_lacks(tmp_path):
    path = str(tmp_path / "diagnose.json")
    identity.claim(path, {"seed": 0, "settings": {"steps": 10}, "deviations": {"k": 3}})
    new = {"seed": 0, "settings": {"steps": 10, "linear_steps": 500}, "deviations": {"k": 3}}
    identity.claim(path, new, defaults={"settings": {"linear_steps": 500}, "deviations": {}})
    with pytest.raises(
        identity.IdentityError, match=r"\(deviations\.k: 3 there, absent now and 1 more"
    ):
        identity.claim(path, {**new, "deviations": {}}, defaults={"deviations": {}})
    with pytest.raises(identity.IdentityError, match="settings.extra: absent there, None now"):
        identity.claim(
            path, {**new, "settings": {**new["settings"], "extra": None}}
        )  # None != absent


def test_an_unreadable_identity_is_refused_with_the_callers_error(tmp_path):
    class MyError(ValueError):
        pass

    path = tmp_path / "run.json"
    path.write_text('{"size": ')
    with pytest.raises(MyError, match="run.json: unreadable run description"):
        identity.claim(str(path), {"size": "x"}, error=MyError)
    path.write_text("[1, 2]")
    with pytest.raises(MyError, match="not a JSON object"):
        identity.claim(str(path), {"size": "x"}, error=MyError)
