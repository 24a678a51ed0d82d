"""Test setup: the CPU backend with 4 fake devices, and objects shared between test files.

The device count is set here, once, before anything imports JAX: ``test_sharding.py``
checks the sharded paths in-process on these devices. Subprocesses the tests start inherit
it. Code that uses every local device by default (``training.train.train``,
``collection.rollout.mjx_rollout_by_shape``) then splits over 4 devices; tests that are not
about sharding pass the ``one_device`` fixture.

``chromium``: the system's headless Chromium, to open a report page in a real browser. A
test that needs it skips when there is none, and fails under CI (``CI=true``), where
``.ci/run`` installs it.
"""

import html
import json
import os
import re
import shutil
import subprocess
import tempfile

N_DEVICES = 4

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as the binaries (experiments/__init__.py)
os.environ.setdefault("MUJOCO_GL", "egl")
_xla_flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in _xla_flags:
    _xla_flags = f"{_xla_flags} --xla_force_host_platform_device_count={N_DEVICES}".strip()
# Compiling dominates the suite's time; XLA's backend optimisations halve it and matter for
# no property tested here (the tests compare runs of one process, or with tolerances).
if "xla_backend_optimization_level" not in _xla_flags:
    _xla_flags += " --xla_backend_optimization_level=0"
os.environ["XLA_FLAGS"] = _xla_flags

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def one_device():
    """``[jax.devices()[0]]``: the ``devices`` argument of a run that is not about sharding."""
    import jax

    return jax.devices()[:1]


@pytest.fixture(scope="session")
def env():
    """The MPL hand, all three shapes (``envs.make`` caches it per config, so every test
    file gets this object and shares its jitted programs)."""
    import envs

    return envs.make("mpl_hand")


@pytest.fixture(scope="session")
def grasp_chunk(env):
    """24 scripted-grasp episodes of 200 steps on C MuJoCo (seed 0): a small grasp dataset."""
    from preco_jax.collection import collect

    return collect.collect_chunk(env, "grasp", "mujoco", 0, 0, 24, 200)


# Headless, offline (every host name resolves to nothing), nothing started in the background.
_CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--host-resolver-rules=MAP * ~NOTFOUND",
)

# Added to a copy of the page: the first script of <head> records every error (scripts,
# resources that fail to load, console.error); at the load event the page's images, tables
# and fetched resources are written into <pre id="__probe"> for --dump-dom to return.
_PROBE_HEAD = """<script>
window.__errors = [];
window.addEventListener("error", e => window.__errors.push(String(e.message ||
  ("failed to load " + (e.target && (e.target.src || e.target.href))))), true);
window.addEventListener("unhandledrejection", e => window.__errors.push(String(e.reason)));
const __consoleError = console.error;
console.error = (...a) => { window.__errors.push(a.join(" ")); __consoleError(...a); };
window.addEventListener("load", () => {
  const out = {
    errors: window.__errors,
    title: document.title,
    images: [...document.images].map(i => ({src: i.src.slice(0, 40), complete: i.complete,
      width: i.naturalWidth, height: i.naturalHeight})),
    tables: [...document.querySelectorAll("table")].map(t => ({id: t.id,
      header: [...t.querySelectorAll("thead th")].map(c => c.textContent),
      rows: [...t.querySelectorAll("tbody tr")].map(r => [...r.cells].map(c => c.textContent))})),
    headings: [...document.querySelectorAll("h1, h2")].map(h => h.textContent),
    resources: performance.getEntriesByType("resource").map(r => r.name),
  };
  const pre = document.createElement("pre");
  pre.id = "__probe";
  pre.textContent = JSON.stringify(out);
  document.body.appendChild(pre);
});
</script>"""


class Chromium:
    """The system's Chromium, headless: ``probe`` loads a page and returns what it saw,
    ``screenshot`` writes a PNG of it. Each call starts a fresh profile."""

    def __init__(self, exe: str, tmp: str):
        self.exe, self.tmp = exe, tmp

    def _run(self, path: str, *args: str) -> subprocess.CompletedProcess:
        profile = tempfile.mkdtemp(dir=self.tmp)
        cmd = [
            self.exe,
            *_CHROMIUM_FLAGS,
            f"--user-data-dir={profile}",
            *args,
            "file://" + os.path.abspath(path),
        ]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr[-2000:]
        return r

    def probe(self, path: str) -> dict:
        """Loads a copy of the page at ``path`` with ``_PROBE_HEAD`` added; returns the
        probe's record: errors, title, images (natural sizes), tables, headings, resources."""
        page = open(path, encoding="utf-8").read()
        head = re.search(r"<head[^>]*>", page)
        assert head, f"{path}: no <head>"
        copy = os.path.join(os.path.dirname(path), "_probe_" + os.path.basename(path))
        with open(copy, "w", encoding="utf-8") as f:
            f.write(page[: head.end()] + _PROBE_HEAD + page[head.end() :])
        try:
            r = self._run(copy, "--virtual-time-budget=10000", "--dump-dom")
        finally:
            os.unlink(copy)
        found = re.search(r'<pre id="__probe">(.*?)</pre>', r.stdout, re.S)
        assert found, f"the probe did not run (load event never fired?): {r.stdout[-500:]}"
        return json.loads(html.unescape(found.group(1)))

    def screenshot(self, path: str, png: str, width: int = 1200, height: int = 2000) -> None:
        self._run(path, f"--screenshot={os.path.abspath(png)}", f"--window-size={width},{height}")


@pytest.fixture(scope="session")
def chromium(tmp_path_factory):
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        why = "no chromium on PATH (Debian: apt-get install chromium; .ci/run installs it)"
        if os.environ.get("CI", "").lower() in ("true", "1"):
            pytest.fail(why)
        pytest.skip(why)
    return Chromium(exe, str(tmp_path_factory.mktemp("chromium")))
