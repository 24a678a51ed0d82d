"""workdir_archive on a synthetic work directory (the passive test covers a real run)."""

import hashlib
import io
import json
import os
import tarfile

import pytest

from preco_jax import workdir_archive as wa


def _workdir(root):
    for rel, text in {
        "seed_0/data.npz": "big",
        "seed_0/preco/checkpoints/2/state": "old",
        "seed_0/preco/checkpoints/4/state": "new",
        "seed_0/stages/collect.json": "{}",
        "report.md": "# r",
    }.items():
        path = os.path.join(root, rel)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path, "w") as f:
            f.write(text)


@pytest.mark.parametrize("without_data_filter", [False, True])
def test_round_trip_leaves_out_data_and_old_checkpoints(tmp_path, monkeypatch, without_data_filter):
    if without_data_filter:  # the fallback for Pythons without tarfile's "data" filter
        monkeypatch.delattr(tarfile, "data_filter", raising=False)
    _workdir(tmp_path / "w")
    m = wa.pack(str(tmp_path / "w"), str(tmp_path / "a"))
    assert m["newest_checkpoints"] == {os.path.join("seed_0", "preco", "checkpoints"): 4}
    wa.unpack(str(tmp_path / "a"), str(tmp_path / "u"))
    u = tmp_path / "u"
    assert (u / "report.md").read_text() == "# r"
    assert (u / "seed_0/preco/checkpoints/4/state").read_text() == "new"
    assert not (u / "seed_0/data.npz").exists()
    assert not (u / "seed_0/preco/checkpoints/2").exists()


def test_member_leaving_the_workdir_is_refused(tmp_path, monkeypatch):
    monkeypatch.delattr(tarfile, "data_filter", raising=False)
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        info = tarfile.TarInfo("../escape.txt")
        info.size = 1
        tar.addfile(info, io.BytesIO(b"x"))
    blob = buf.getvalue()
    os.makedirs(tmp_path / "a")
    (tmp_path / "a" / "workdir.tar.gz.000").write_bytes(blob)
    manifest = {"parts": [{"name": "workdir.tar.gz.000", "bytes": len(blob)}],
                "sha256": hashlib.sha256(blob).hexdigest()}  # fmt: skip
    (tmp_path / "a" / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(wa.ArchiveError, match="unsafe member"):
        wa.unpack(str(tmp_path / "a"), str(tmp_path / "u"))
    assert not (tmp_path / "escape.txt").exists()


def test_missing_manifest_is_one_clear_error(tmp_path):
    with pytest.raises(wa.ArchiveError, match="missing or unreadable manifest"):
        wa.unpack(str(tmp_path), str(tmp_path / "u"))
