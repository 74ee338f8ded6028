"""Issue 11 item 3, an install an operator can trust: systemd/install.sh leaves code, models and
cards root-owned and writable by nobody else, whoever owns the checkout; the unit keeps the service
to its state and log directories; the model that runs is the one whose sha256 was checked."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import stat
import subprocess
from pathlib import Path

import numpy as np
import pytest

from ys3am_edge.perception.session import open_session

REPO = Path(__file__).resolve().parents[1]
MODELS = REPO / "models"
DET, SEG = MODELS / "ys3am-lite0-320-int8.onnx", MODELS / "ys3am-seg5-lite0-64-int8.onnx"
OTHER_UID = 54321  # the checkout's owner: a normal user, not root, not the service user
IGNORED = shutil.ignore_patterns(".venv", ".git", "*.egg-info", "__pycache__", ".pytest_cache", ".ruff_cache",
                                 ".hypothesis", "ys3am-output")

needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="chown of the checkout copy to another uid needs root")


def _user_checkout(tmp_path: Path) -> Path:
    """A copy of this checkout as a normal user with umask 002 leaves it: owned by OTHER_UID, files 664
    (one 666), directories 775, plus a symlinked model card pointing at a file only that user controls."""
    src = tmp_path / "checkout"
    shutil.copytree(REPO, src, ignore=IGNORED, symlinks=True)
    outside = tmp_path / "user-home" / "notes.txt"
    outside.parent.mkdir()
    outside.write_text("the user's own file\n")
    (src / "models" / "notes.txt").symlink_to(outside)
    for path in [src, *src.rglob("*")]:
        if path.is_symlink():
            os.lchown(path, OTHER_UID, OTHER_UID)
            continue
        os.chown(path, OTHER_UID, OTHER_UID)
        mode = path.stat().st_mode
        os.chmod(path, 0o775 if stat.S_ISDIR(mode) or mode & 0o100 else 0o664)
    os.chown(outside, OTHER_UID, OTHER_UID)
    os.chmod(src / "models" / DET.name, 0o666)
    os.chmod(src / "models" / DET.with_suffix(".json").name, 0o4775)  # a set-id bit, too
    return src


def _not_root_safe(path: Path) -> str | None:
    """Why someone other than root could change `path` (None: only root can)."""
    st = path.lstat()
    if stat.S_ISLNK(st.st_mode):
        return "a symlink"
    if st.st_uid != 0 or st.st_gid != 0:
        return f"owned by {st.st_uid}:{st.st_gid}"
    if st.st_mode & 0o022:
        return f"group/other-writable ({stat.filemode(st.st_mode)})"
    if st.st_mode & 0o6000:
        return f"set-id ({stat.filemode(st.st_mode)})"
    want = (0o755,) if stat.S_ISDIR(st.st_mode) else (0o644, 0o755)
    if stat.S_IMODE(st.st_mode) not in want:
        return f"mode {oct(stat.S_IMODE(st.st_mode))}"
    return None


def _install(checkout: Path, root: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(checkout / "systemd" / "install.sh"), "--root", str(root), *extra],
                          capture_output=True, text=True, timeout=120)


@needs_root
def test_install_from_another_users_checkout_is_root_owned_and_read_only(tmp_path):
    checkout = _user_checkout(tmp_path)
    root = tmp_path / "root"
    r = _install(checkout, root)
    assert r.returncode == 0, r.stderr
    dest = root / "opt" / "ys3am-edge"
    installed = [dest, *dest.rglob("*")]
    assert len(installed) > 50 and (dest / "models" / DET.name).is_file()
    bad = {str(p.relative_to(root)): why for p in installed if (why := _not_root_safe(p))}
    assert not bad, bad
    # the symlink became a root-owned copy: the user changing their file changes nothing installed
    notes = dest / "models" / "notes.txt"
    assert not notes.is_symlink() and notes.read_text() == "the user's own file\n"
    # the directories above PREFIX, and everything under /etc it wrote, are root's too
    etc = [root / "opt", *(root / "etc" / "ys3am-edge").rglob("*"), root / "etc" / "ys3am-edge",
           root / "etc/systemd/system/ys3am-edge.service", root / "etc/udev/rules.d/99-ys3am-edge.rules",
           root / "etc/systemd/network/80-ys3am-can.network"]
    bad = {str(p.relative_to(root)): why for p in etc if (why := _not_root_safe(p))}
    assert not bad, bad
    # the installed model is byte for byte the checkout's, and still matches its card
    card = json.loads((dest / "models" / DET.with_suffix(".json").name).read_text())
    assert hashlib.sha256((dest / "models" / DET.name).read_bytes()).hexdigest() == card["sha256"]
    assert not (dest / "ys3am_edge" / "__pycache__").exists()


@needs_root
def test_reinstall_over_an_install_another_user_could_write_starts_afresh(tmp_path):
    checkout = _user_checkout(tmp_path)
    root = tmp_path / "root"
    dest = root / "opt" / "ys3am-edge"
    dest.mkdir(parents=True)
    planted = dest / "ys3am_edge" / "sitecustomize.py"  # what an older, user-writable install may hold
    planted.parent.mkdir()
    planted.write_text("print('planted')\n")
    os.chown(planted, OTHER_UID, OTHER_UID)
    kept_cfg = root / "etc" / "ys3am-edge" / "ys3am-edge.toml"  # a kept config, left user-writable
    kept_cfg.parent.mkdir(parents=True)
    kept_cfg.write_text("[run]\nmetrics_port = 9105\n")
    os.chown(kept_cfg, OTHER_UID, OTHER_UID)
    os.chmod(kept_cfg, 0o666)
    r = _install(checkout, root)
    assert r.returncode == 0, r.stderr
    assert "installing afresh" in r.stderr
    assert not planted.exists()
    assert kept_cfg.read_text() == "[run]\nmetrics_port = 9105\n" and _not_root_safe(kept_cfg) is None
    # metrics on: the drop-in allows binding that one port (the unit denies every other)
    dropin = root / "etc/systemd/system/ys3am-edge.service.d/metrics.conf"
    assert "SocketBindAllow=tcp:9105" in dropin.read_text() and _not_root_safe(dropin) is None
    # metrics off again: the drop-in goes
    kept_cfg.write_text("[run]\nmetrics_port = 0\n")
    r = _install(checkout, root)
    assert r.returncode == 0, r.stderr
    assert not dropin.exists() and "installing afresh" not in r.stderr


@needs_root
def test_install_refuses_a_prefix_parent_another_user_can_write(tmp_path):
    checkout = _user_checkout(tmp_path)
    root = tmp_path / "root"
    (root / "opt").mkdir(parents=True)
    os.chown(root / "opt", OTHER_UID, OTHER_UID)
    r = _install(checkout, root)
    assert r.returncode == 1 and len(r.stderr.strip().splitlines()) == 1 and "/opt is writable" in r.stderr, r.stderr
    assert not (root / "opt" / "ys3am-edge" / "ys3am_edge").exists()


def test_the_unit_writes_only_its_state_and_log_directories():
    unit = (REPO / "systemd" / "ys3am-edge.service").read_text().splitlines()
    keys = {ln.split("=", 1)[0]: ln.split("=", 1)[1] for ln in unit if "=" in ln and not ln.startswith("#")}
    assert keys["ProtectSystem"] == "strict" and keys["ProtectHome"] == "yes" and keys["PrivateTmp"] == "yes"
    assert keys["User"] == "ys3am" and keys["StateDirectory"] == "ys3am-edge" and keys["LogsDirectory"] == "ys3am-edge"
    for key in ("ReadWritePaths", "BindPaths", "ReadWriteDirectories", "CacheDirectory", "RuntimeDirectory"):
        assert key not in keys, key
    assert keys["SocketBindDeny"] == "any" and "SocketBindAllow" not in keys
    assert keys["MemoryHigh"] and keys["MemoryMax"] and int(keys["TasksMax"]) > 0 and int(keys["Nice"]) < 0
    from ys3am_edge.config import load_config

    assert str(load_config(REPO / "systemd" / "harvester.toml").run.output_dir) == "/var/lib/ys3am-edge"


# --- the model bytes that were hashed are the bytes that run -----------------------------------------


def _model_dir(tmp_path: Path) -> Path:
    d = tmp_path / "models"
    d.mkdir()
    for m in (DET, SEG):
        shutil.copy(m, d / m.name)
        shutil.copy(m.with_suffix(".json"), d / m.with_suffix(".json").name)
    return d / DET.name


def test_a_model_swapped_after_the_hash_is_not_what_runs(tmp_path, monkeypatch):
    """Between the sha256 check and ONNX Runtime building the session, the file is replaced by another
    valid model (the segmenter). The session must still be the detector that was hashed."""
    import onnxruntime as ort

    model = _model_dir(tmp_path)
    card_sha = json.loads(model.with_suffix(".json").read_text())["sha256"]
    real = ort.InferenceSession
    given: list[object] = []

    def swapping(what, *args, **kwargs):
        given.append(what)
        model.write_bytes(SEG.read_bytes())  # the swap, after the hash, before the load
        return real(what, *args, **kwargs)

    monkeypatch.setattr(ort, "InferenceSession", swapping)
    s = open_session(model, role="detector")
    assert len(given) == 1 and isinstance(given[0], bytes)
    assert hashlib.sha256(given[0]).hexdigest() == card_sha
    assert s.input_shape == (1, 3, 320, 320)
    assert s.run(np.zeros(s.input_shape, np.float32))[0].ndim == 3  # a detector's output, not a mask
    assert model.read_bytes() == SEG.read_bytes()  # the swap did happen


def test_a_model_that_is_a_directory_is_one_line(tmp_path):
    from ys3am_edge.errors import UserError

    d = tmp_path / "m.onnx"
    d.mkdir()
    with pytest.raises(UserError, match="not a regular file"):
        open_session(d)
