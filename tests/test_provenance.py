"""A run's provenance: the exact command, versions, hardware, source revision."""

import importlib.metadata
import os
import shlex
import subprocess
import sys

import jax

from preco_jax import provenance, report_doc

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_run_info_names_this_process(monkeypatch):
    for k in provenance.RECORDED_ENV:
        monkeypatch.delenv(k, raising=False)
    info = provenance.run_info()
    assert info["command"] == shlex.join(sys.orig_argv)
    assert shlex.split(info["command"])[0] == sys.orig_argv[0]
    assert info["cwd"] == os.getcwd()
    assert info["packages"]["jax"] == jax.__version__
    assert info["packages"]["mujoco"] == importlib.metadata.version("mujoco")
    assert info["devices"] == [f"{len(jax.devices())} x cpu (cpu)"]
    assert info["cpu"].endswith(f", {os.cpu_count()} logical cores")


def test_the_recorded_command_sets_the_environment_the_run_had(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "egl")
    monkeypatch.setenv("XLA_FLAGS", "--xla_a=1 --xla_b=2")
    monkeypatch.delenv("JAX_PLATFORMS", raising=False)
    monkeypatch.delenv("CUDA_VISIBLE_DEVICES", raising=False)
    words = shlex.split(provenance.command())
    assert words[:2] == ["MUJOCO_GL=egl", "XLA_FLAGS=--xla_a=1 --xla_b=2"]
    assert words[2:] == list(sys.orig_argv)


def test_source_revision_is_the_checkout_commit():
    git = subprocess.run(["git", "-C", ROOT, "rev-parse", "HEAD"], capture_output=True, text=True)
    revision = provenance.source_revision()
    if git.returncode != 0:
        assert revision.endswith("not a git checkout")
    else:
        assert revision.split(" ")[0] == git.stdout.strip()


def test_run_section_holds_the_command_and_versions():
    info = provenance.run_info()
    section = provenance.run_section(info)
    (code,) = [b for b in section.blocks if isinstance(b, report_doc.Code)]
    assert code.text == info["command"]
    (table,) = [b for b in section.blocks if isinstance(b, report_doc.Table)]
    rows = dict(table.rows)
    assert rows["jax"] == jax.__version__ and rows["JAX devices"] == info["devices"][0]
    assert {"python", "jaxlib", "flax", "optax", "mujoco", "CPU", "preco-jax source"} <= set(rows)
