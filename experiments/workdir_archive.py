"""CLI of ``preco_jax.workdir_archive``: carry a run's work directory between machines.

    python -m experiments.workdir_archive --mode=pack --workdir=W --archive_dir=DIR
    python -m experiments.workdir_archive --mode=unpack --workdir=W --archive_dir=DIR

For a GPU call: unpack the carried archive (if any), run with ``--time_budget_s``, pack into
``$OUT``; the datasets are left out and re-collected (see the library module).
"""

from __future__ import annotations

import sys
import tarfile

from absl import app, flags

from preco_jax.workdir_archive import pack, unpack

_MODE = flags.DEFINE_enum("mode", None, ["pack", "unpack"], "pack W into DIR, or DIR into W")
_WORKDIR = flags.DEFINE_string("workdir", None, "the run's work directory")
_ARCHIVE = flags.DEFINE_string("archive_dir", None, "folder of the parts and manifest")
_PART_MIB = flags.DEFINE_float("part_mib", 15.0, "largest part, MiB")


def main(argv) -> None:
    if len(argv) > 1:
        print(f"error: unexpected arguments {argv[1:]}", file=sys.stderr)
        sys.exit(1)
    try:
        if not _MODE.value or not _WORKDIR.value or not _ARCHIVE.value:
            raise ValueError("--mode, --workdir and --archive_dir are required")
        if _MODE.value == "pack":
            m = pack(_WORKDIR.value, _ARCHIVE.value, _PART_MIB.value)
            total = sum(p["bytes"] for p in m["parts"])
            print(
                f"packed {_WORKDIR.value} into {len(m['parts'])} part(s), {total / 2**20:.1f} MiB"
            )
        else:
            unpack(_ARCHIVE.value, _WORKDIR.value)
            print(f"unpacked {_ARCHIVE.value} into {_WORKDIR.value}")
    except (ValueError, OSError, tarfile.TarError) as e:
        print(f"error: {e}", file=sys.stderr, flush=True)
        sys.exit(1)


if __name__ == "__main__":
    app.run(main)
