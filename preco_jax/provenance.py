"""Where a run's results came from: the command, the versions, the hardware.

``run_info()`` reads them from the running process: the exact command line
(``sys.orig_argv``, the interpreter and ``-m module`` included) and its working directory,
the project's git commit, the versions of Python and of the packages the results depend
on, the JAX devices and the host's CPU. ``run_section(info)`` is the report's section of
them. JAX devices are listed only when the process has already imported JAX (a run always
has), so reading the rest stays cheap.
"""

from __future__ import annotations

import collections
import datetime
import importlib.metadata
import os
import platform
import shlex
import subprocess
import sys

from preco_jax import report_doc

PACKAGES = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "flax", "optax", "numpy")


def _version(name: str) -> str:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def source_revision() -> str:
    """The git commit of the checkout this package is imported from (``+ uncommitted
    changes`` when tracked files differ from it), or why there is none."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    try:
        git = lambda *a: subprocess.run(  # noqa: E731
            ["git", "-C", root, *a], capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        commit = git("rev-parse", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return f"{root}: not a git checkout"
    return f"{commit}{' + uncommitted changes' if dirty else ''}"


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux, else ``platform.processor()``)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def jax_devices() -> list[str]:
    """``"<count> x <platform> (<device kind>)"`` per kind of JAX device, or ``[]`` when
    this process has not imported JAX."""
    if "jax" not in sys.modules:
        return []
    import jax

    kinds = collections.Counter((d.platform, d.device_kind) for d in jax.devices())
    return [f"{n} x {p} ({k})" for (p, k), n in kinds.items()]


# Environment variables that change what a run does or where it runs: the recorded command
# sets them as this process had them, so that it reproduces the run as written.
RECORDED_ENV = ("MUJOCO_GL", "JAX_PLATFORMS", "CUDA_VISIBLE_DEVICES", "XLA_FLAGS")


def command() -> str:
    """This process's command line, prefixed by the ``RECORDED_ENV`` variables it has."""
    env = [f"{k}={shlex.quote(os.environ[k])}" for k in RECORDED_ENV if k in os.environ]
    return " ".join(
        [*env, shlex.join(getattr(sys, "orig_argv", None) or [sys.executable, *sys.argv])]
    )


def run_info() -> dict:
    """The command, working directory, versions and hardware of this process, and the time."""
    return {
        "command": command(),
        "cwd": os.getcwd(),
        "time": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC"),
        "python": f"{platform.python_implementation()} {platform.python_version()}",
        "packages": {name: _version(name) for name in PACKAGES},
        "source": source_revision(),
        "platform": platform.platform(),
        "cpu": f"{cpu_model()}, {os.cpu_count()} logical cores",
        "devices": jax_devices(),
    }


def run_section(
    info: dict, heading: str = "Run: command, versions, hardware"
) -> report_doc.Section:
    """The report section of ``run_info()``'s record."""
    rows = [
        ("written", info["time"]),
        ("working directory", f"`{info['cwd']}`"),
        ("preco-jax source", info["source"]),
        ("python", info["python"]),
        *((name, v) for name, v in info["packages"].items()),
        ("platform", info["platform"]),
        ("CPU", info["cpu"]),
        ("JAX devices", "; ".join(info["devices"]) or "JAX not loaded"),
    ]
    return report_doc.section(
        heading,
        report_doc.Paragraph(
            "The command that wrote this report (a resumed run lists the last of its commands):"
        ),
        report_doc.Code(info["command"], "sh"),
        report_doc.table(("item", "value"), rows),
    )
