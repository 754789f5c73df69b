"""Cache faults: an entry moved under another key, a cache that cannot be written (warm or empty)."""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import pytest

from etmpc_gym import cache
from etmpc_gym.cache import CacheWarning, verified, write_atomic

HAS_CC = shutil.which("gcc") is not None or shutil.which("cc") is not None


def test_an_entry_swapped_with_its_record_under_another_key_is_refused(tmp_path) -> None:
    a, b = tmp_path / "nmpc_aaaa.so", tmp_path / "nmpc_bbbb.so"
    write_atomic(a, b"library of horizon 20")
    write_atomic(b, b"library of horizon 10")  # the same size, valid on its own
    assert json.loads((tmp_path / "nmpc_aaaa.so.integrity").read_text())["entry"] == a.name
    for suffix in ("", cache.INTEGRITY_SUFFIX):  # b and its record moved under a's key
        shutil.copyfile(tmp_path / (b.name + suffix), tmp_path / (a.name + suffix))
    assert verified(b)
    with pytest.warns(CacheWarning, match="its record is that of another entry, 'nmpc_bbbb.so'"):
        assert not verified(a)
    assert not a.exists()


def test_a_record_without_its_entry_name_still_verifies(tmp_path) -> None:
    """Records written before they named their entry stay valid (no rebuild of every cache)."""
    entry = tmp_path / "old.json"
    write_atomic(entry, b"{}")
    record = tmp_path / ("old.json" + cache.INTEGRITY_SUFFIX)
    data = json.loads(record.read_text())
    del data["entry"]
    record.write_text(json.dumps(data))
    assert verified(entry)


@pytest.fixture
def read_only(monkeypatch):
    """Make every write under a folder fail as on a read-only file system (os.open, os.mkdir, rename)."""

    def install(root: Path) -> None:
        root = str(root)
        real_open, real_mkdir, real_replace = os.open, os.mkdir, os.replace
        writing = os.O_WRONLY | os.O_RDWR | os.O_CREAT

        def refuse(path) -> None:
            if os.fspath(path).startswith(root):
                raise OSError(errno.EROFS, "Read-only file system", os.fspath(path))

        def fake_open(path, flags, *args, **kwargs):
            if flags & writing:
                refuse(path)
            return real_open(path, flags, *args, **kwargs)

        def fake_mkdir(path, *args, **kwargs):
            if not os.path.isdir(path):
                refuse(path)
            return real_mkdir(path, *args, **kwargs)

        def fake_replace(src, dst, *args, **kwargs):
            refuse(dst)
            return real_replace(src, dst, *args, **kwargs)

        monkeypatch.setattr(os, "open", fake_open)
        monkeypatch.setattr(os, "mkdir", fake_mkdir)
        monkeypatch.setattr(os, "replace", fake_replace)

    return install


def _build(horizon: int = 15):
    from etmpc_gym.mpc.nmpc import RobustNMPC
    from etmpc_gym.robots import load_robot

    robot = load_robot("two_link")
    mpc = RobustNMPC(robot, horizon=horizon, constants_samples=50)
    plan = mpc.solve(robot.x_start, warm_start=False)
    return mpc, plan


@pytest.mark.skipif(not HAS_CC, reason="no C compiler")
def test_a_warm_read_only_cache_serves_its_entries_without_a_lock(tmp_path, monkeypatch, read_only) -> None:
    monkeypatch.setenv("ETMPC_GYM_CACHE", str(tmp_path))
    _, first = _build()
    for lock in tmp_path.rglob("*.lock"):
        lock.unlink()  # a cache copied without its lock files, then mounted read-only
    read_only(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error", CacheWarning)  # nothing to warn about: every entry is there
        mpc, plan = _build()
    assert mpc.build_log["compiled"] and mpc.build_log["cache_hit"]
    assert plan.success and plan.cost == first.cost


@pytest.mark.skipif(not HAS_CC, reason="no C compiler")
def test_an_empty_read_only_cache_builds_uncached_with_a_warning(tmp_path, monkeypatch, read_only) -> None:
    root = tmp_path / "missing"
    monkeypatch.setenv("ETMPC_GYM_CACHE", str(root))
    read_only(tmp_path)
    with pytest.warns(CacheWarning) as caught:
        mpc, plan = _build()
    messages = " ".join(str(w.message) for w in caught)
    assert "computing them without it" in messages and "not cached" in messages
    assert mpc.build_log["compiled"] and plan.success
    assert not root.exists()


@pytest.mark.skipif(not HAS_CC, reason="no C compiler")
def test_a_real_read_only_file_system(tmp_path) -> None:
    """The same on a tmpfs remounted read-only (where the machine lets this process mount one)."""
    mount = tmp_path / "ro"
    mount.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "none", str(mount)], capture_output=True).returncode:
        pytest.skip("mounting a tmpfs is not permitted here")
    try:
        code = textwrap.dedent(
            """
            import warnings
            from etmpc_gym.mpc.nmpc import RobustNMPC
            from etmpc_gym.robots import load_robot
            warnings.simplefilter("always")
            with warnings.catch_warnings(record=True) as caught:
                robot = load_robot("two_link")
                plan = RobustNMPC(robot, horizon=15, constants_samples=50).solve(robot.x_start)
            print("RESULT", plan.success, sum(w.category.__name__ == "CacheWarning" for w in caught))
            """
        )
        env = {**os.environ, "ETMPC_GYM_CACHE": str(mount / "cache")}
        here = str(Path(__file__).resolve().parents[1])  # this checkout's package, in the child too
        env["PYTHONPATH"] = os.pathsep.join([here, env.get("PYTHONPATH", "")])

        def run() -> list[str]:
            done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
            assert done.returncode == 0, done.stderr[-2000:]
            return done.stdout.split("RESULT")[-1].split()

        assert run() == ["True", "0"]  # fills the cache
        subprocess.run(["mount", "-o", "remount,ro", str(mount)], check=True)
        assert run() == ["True", "0"]  # warm and read-only: loads, no lock, no warning
        env["ETMPC_GYM_CACHE"] = str(mount / "empty")
        result = run()
        assert result[0] == "True" and int(result[1]) >= 1  # empty and read-only: builds, warns
    finally:
        subprocess.run(["umount", str(mount)], capture_output=True)
