"""Runs many ``python -m experiments.<binary> ARGS`` cases from one warm Python process.

Each case costs 1-3 s of interpreter, JAX, absl and numpy start-up as its own subprocess.
This runner (``python tests/cli_runner.py`` with the cases as JSON on stdin) imports those
libraries once and forks one child per case, a few at a time; the child runs the binary as
``__main__`` with its own argv, stdout and stderr, as a fresh ``python -m`` would (nothing of
the project is imported before the fork, so every binary defines its flags in a clean
process). It prints ``{name: [returncode, stdout, stderr]}`` as JSON; a case still running
at the deadline is killed (returncode -9).
"""

from __future__ import annotations

import json
import os
import runpy
import sys
import tempfile
import time
import traceback

PARALLEL = 4


def _child(binary: str, args: list[str], out_path: str, err_path: str) -> None:
    out_fd = os.open(out_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
    err_fd = os.open(err_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
    os.dup2(out_fd, 1)
    os.dup2(err_fd, 2)
    code = 0
    try:
        sys.argv = [f"experiments/{binary}.py", *args]
        runpy.run_module(f"experiments.{binary}", run_name="__main__", alter_sys=True)
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        if not isinstance(e.code, (int, type(None))):
            print(e.code, file=sys.stderr)
    except BaseException:  # noqa: BLE001 - a crash is what the tests look for
        traceback.print_exc()
        code = 1
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


def run_cases(cases: dict[str, list[str]], timeout_s: float) -> dict[str, list]:
    with tempfile.TemporaryDirectory(prefix="cli_runner_") as tmp:
        return _run_cases(cases, timeout_s, tmp)


def _run_cases(cases: dict[str, list[str]], timeout_s: float, tmp: str) -> dict[str, list]:
    pending, running, done = list(cases.items()), {}, {}
    deadline = time.monotonic() + timeout_s
    while pending or running:
        while pending and len(running) < PARALLEL:
            name, (binary, *args) = pending.pop(0)
            stem = os.path.join(tmp, str(len(done) + len(running)))
            out_path, err_path = f"{stem}.out", f"{stem}.err"
            pid = os.fork()
            if pid == 0:
                _child(binary, args, out_path, err_path)
            running[pid] = (name, out_path, err_path)
        pid, status = os.waitpid(-1, os.WNOHANG)
        if pid == 0:
            if time.monotonic() > deadline:
                for p in running:
                    os.kill(p, 9)
            time.sleep(0.02)
            continue
        name, out_path, err_path = running.pop(pid)
        code = os.waitstatus_to_exitcode(status)
        with open(out_path) as f, open(err_path) as g:
            done[name] = [code, f.read(), g.read()]
    return done


def main() -> None:
    request = json.loads(sys.stdin.read())
    # The libraries every binary imports, loaded once before the children fork.
    import absl.app  # noqa: F401
    import absl.flags  # noqa: F401
    import jax  # noqa: F401
    import numpy  # noqa: F401

    results = run_cases(request["cases"], request["timeout_s"])
    sys.stdout.write(json.dumps(results))


if __name__ == "__main__":
    main()
