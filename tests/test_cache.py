"""The disk cache (`etmpc_gym.cache`): root, keys, integrity records, damaged entries, recomputation."""

from __future__ import annotations

import json
import math
import os
import shutil
import stat
import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from etmpc_gym import cache, cache_keys
from etmpc_gym.cache import CacheWarning, UnsafeCacheError, remove_entry, write_atomic
from etmpc_gym.mpc.constants import Constants, cached_constants, constants_path


def simple(**changes: float) -> Constants:
    """Hand-made constants (the cache stores and checks them; their values do not matter here)."""
    base = Constants(
        **dict.fromkeys(("L_f", "L_fd", "L_c", "L_F", "L_V", "L_E"), 2.0),
        **dict.fromkeys(("alpha_cost", "lambda_min_Q", "lambda_min_QR"), 0.1),
        safety_factor=1.1,
        samples=10,
        region="box",
        method="hand-made",
    )
    return replace(base, **changes)


def test_root_is_created_private_and_a_world_writable_one_is_refused(tmp_path, monkeypatch) -> None:
    root = tmp_path / "fresh" / "cache"
    monkeypatch.setenv("ETMPC_GYM_CACHE", str(root))
    assert cache.cache_root() == root
    assert stat.S_IMODE(root.stat().st_mode) & 0o077 == 0
    assert stat.S_IMODE(cache.section("nlp").stat().st_mode) & 0o077 == 0
    root.chmod(0o777)
    with pytest.raises(UnsafeCacheError, match="writable by every user.*chmod o-w"):
        cache.cache_root()
    root.chmod(0o700)
    (root / "nlp").chmod(0o757)
    with pytest.raises(UnsafeCacheError, match="nlp"):
        cache.section("nlp")
    file_root = tmp_path / "a-file"
    file_root.write_text("")
    monkeypatch.setenv("ETMPC_GYM_CACHE", str(file_root))
    with pytest.raises(NotADirectoryError, match="not a folder"):
        cache.cache_root()


def test_content_key_is_order_free_exact_and_rejects_objects() -> None:
    a = cache_keys.content_key({"x": np.array([1.0, 2.0]), "y": (1, "a")}, b"source")
    assert a == cache_keys.content_key({"y": [1, "a"], "x": [1.0, 2.0]}, b"source")
    assert a != cache_keys.content_key({"y": [1, "a"], "x": [1.0, 2.0 + 1e-15]}, b"source")
    assert a != cache_keys.content_key({"y": [1, "a"], "x": [1.0, 2.0]}, b"sourcf")
    assert json.dumps(cache_keys.canonical({"n": math.nan}), allow_nan=False)
    with pytest.raises(ValueError, match="JSON-like"):
        cache_keys.content_key(object())


def test_write_atomic_then_verify_and_heal(tmp_path) -> None:
    entry = tmp_path / "entry.bin"
    cache.write_atomic(entry, b"0123456789")
    record = json.loads((tmp_path / "entry.bin.integrity").read_text())
    assert record["size"] == 10
    assert cache.verified(entry)
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
    entry.write_bytes(b"01234")
    with pytest.warns(CacheWarning, match="size 5 bytes, its record says 10"):
        assert not cache.verified(entry, "thing")
    assert not entry.exists() and not (tmp_path / "entry.bin.integrity").exists()
    # an entry without its record (a writer that died between the renames, an old cache) is not trusted
    entry.write_bytes(b"x")
    with pytest.warns(CacheWarning, match="no integrity record"):
        assert not cache.verified(entry)
    assert not cache.verified(tmp_path / "missing")  # missing: no warning, just a miss


def _urdf_with_mass(folder: Path, mass: float) -> Path:
    folder.mkdir()
    text = textwrap.dedent(
        f"""\
        <robot name="arm">
          <link name="base"/>
          <link name="l1"><inertial><origin xyz="0.25 0 0"/><mass value="2.0"/>
            <inertia ixx="0.01" iyy="0.05" izz="0.05" ixy="0" ixz="0" iyz="0"/></inertial></link>
          <link name="l2"><inertial><origin xyz="0.2 0 0"/><mass value="{mass}"/>
            <inertia ixx="0.01" iyy="0.04" izz="0.04" ixy="0" ixz="0" iyz="0"/></inertial></link>
          <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 1 0"/>
            <limit lower="-3.14" upper="3.14" velocity="3" effort="60"/></joint>
          <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/>
            <origin xyz="0.5 0 0"/><axis xyz="0 1 0"/>
            <limit lower="-3.14" upper="3.14" velocity="3" effort="40"/></joint>
        </robot>
        """
    )
    path = folder / "arm.urdf"
    path.write_text(text)
    return path


def test_constants_key_covers_the_model_content_not_the_file_name(tmp_path, monkeypatch) -> None:
    from etmpc_gym.mpc.nmpc import RobustNMPC
    from etmpc_gym.robots import load_robot

    monkeypatch.setenv("ETMPC_GYM_CACHE", str(tmp_path / "cache"))
    light = load_robot(str(_urdf_with_mass(tmp_path / "a", 1.0)))
    heavy = load_robot(str(_urdf_with_mass(tmp_path / "b", 1.5)))
    same = load_robot(str(_urdf_with_mass(tmp_path / "c", 1.0)))
    settings = {"horizon": 3, "compile": False, "constants_samples": 50, "robust": False}
    mpcs = [RobustNMPC(robot, **settings) for robot in (light, heavy, same)]
    keys = [cache_keys.content_key(m._cache_key()) for m in mpcs]
    assert keys[0] != keys[1], "one different mass must give another cache entry"
    assert keys[0] == keys[2], "the same content under another folder shares the entry"
    assert mpcs[0].constants.L_fd != mpcs[1].constants.L_fd
    files = sorted((tmp_path / "cache" / "constants").glob("*.json"))
    assert len(files) == 2
    for file in files:  # valid JSON (no NaN), with its integrity record beside it
        json.loads(file.read_text(), parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
        assert file.with_name(file.name + ".integrity").is_file()


def test_a_damaged_constants_entry_is_recomputed(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("ETMPC_GYM_CACHE", str(tmp_path))
    key = {"robot": "x"}
    cached_constants(key, simple)
    path = constants_path(key)
    path.write_bytes(path.read_bytes()[:20])
    with pytest.warns(CacheWarning, match="damaged constants"):
        got = cached_constants(key, lambda: simple(L_fd=3.0))
    assert got.L_fd == 3.0 and cache.verified(path)


def test_cache_round_trip(tmp_path, monkeypatch):
    monkeypatch.setenv("ETMPC_GYM_CACHE", str(tmp_path))
    key = {"robot": "two_link", "dt": 0.05, "Q": np.eye(2), "limits": (1.0, 2.0)}
    calls = []

    def compute():
        calls.append(1)
        return simple(L_E=math.nan)

    first = cached_constants(key, compute)
    path = constants_path(key)
    assert path.is_file() and path.parent == tmp_path / "constants"
    second = cached_constants(dict(reversed(list(key.items()))), compute)  # key order does not matter
    assert len(calls) == 1
    assert second.L_fd == first.L_fd and math.isnan(second.L_E) and second.method == first.method
    assert not list(path.parent.glob("*.tmp"))
    # a different key misses
    cached_constants({**key, "dt": 0.01}, compute)
    assert len(calls) == 2


def test_cache_corrupt_file_recomputed(tmp_path, monkeypatch):
    monkeypatch.setenv("ETMPC_GYM_CACHE", str(tmp_path))
    key = {"robot": "two_link"}
    cached_constants(key, simple)
    path = constants_path(key)
    path.write_text("{not json")
    calls = []

    def compute():
        calls.append(1)
        return simple(L_fd=2.5)

    with pytest.warns(CacheWarning, match="damaged constants.*rebuilding"):
        got = cached_constants(key, compute)
    assert calls == [1] and got.L_fd == 2.5
    assert json.loads(path.read_text())["constants"]["L_fd"] == 2.5
    # a file that passes its integrity record but holds invalid content is recomputed as well
    data = json.loads(path.read_text())
    data["constants"]["L_fd"] = -1.0
    remove_entry(path)
    write_atomic(path, json.dumps(data).encode())
    with pytest.warns(CacheWarning, match="recomputing"):
        assert cached_constants(key, compute).L_fd == 2.5
    assert calls == [1, 1]


def test_cache_key_must_be_json_like(tmp_path, monkeypatch):
    monkeypatch.setenv("ETMPC_GYM_CACHE", str(tmp_path))
    with pytest.raises(ValueError, match="JSON-like"):
        cached_constants({"model": object()}, simple)


@pytest.mark.skipif(shutil.which("gcc") is None and shutil.which("cc") is None, reason="no C compiler")
@pytest.mark.parametrize("fraction", [0.0, 0.5])
def test_trigger_env_builds_again_after_its_solver_was_truncated(tmp_path, fraction) -> None:
    """The issue's reproduction: build, truncate the cached `.so`, build again (here: another process)."""
    env = {**os.environ, "ETMPC_GYM_CACHE": str(tmp_path)}
    build = textwrap.dedent(
        """\
        import warnings, gymnasium as gym, etmpc_gym
        from etmpc_gym.mpc.settings import MPCSettings
        warnings.simplefilter("always")
        with warnings.catch_warnings(record=True) as caught:
            e = gym.make("etmpc_gym/TwoLinkArmTrigger-v0", mpc_settings=MPCSettings(horizon=4,
                         constants_samples=50), max_episode_steps=3)
        e.reset(seed=0)
        for _ in range(3):
            e.step(1)
        log = e.unwrapped.mpc.build_log
        print("RESULT", log["compiled"], log["cache_hit"],
              any(w.category.__name__ == "CacheWarning" for w in caught))
        """
    )

    def run() -> str:
        done = subprocess.run(
            [sys.executable, "-c", build], env=env, capture_output=True, text=True, timeout=300
        )
        assert done.returncode == 0, f"exit {done.returncode}: {done.stderr[-2000:]}"
        return done.stdout.split("RESULT")[-1].split()

    assert run() == ["True", "False", "False"]
    # the NLP solver's library (the plan's nominal rollout has one of its own, `nmpc_rollout_*`)
    libraries = [p for p in (tmp_path / "nlp").glob("nmpc_*.so") if not p.name.startswith("nmpc_rollout")]
    assert len(libraries) == 1
    size = libraries[0].stat().st_size
    with open(libraries[0], "r+b") as handle:
        handle.truncate(int(size * fraction))
    assert run() == ["True", "False", "True"]  # detected, rebuilt, warned
    assert libraries[0].stat().st_size == size
    assert run() == ["True", "True", "False"]  # healed: a plain cache hit again
