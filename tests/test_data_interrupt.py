"""Preprocessing killed part-way: the next run finishes the cache; nothing half-built is read."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
from hydra import compose, initialize_config_dir

from data import preprocess
from data.cache.verify import verify_split
from tests.helpers import REPO


def _overrides(tiny_world, cache_root) -> list[str]:
    return [
        "data=nuscenes",
        f"data.dataroot={tiny_world}",
        f"data.cache_root={cache_root}",
        f"paths.root={cache_root.parent}",
        "data.shard_size=8",
        "data.preprocess_workers=1",
        "data.progress=false",
    ]


def _preprocess_in_process(tiny_world, cache_root) -> None:
    """The same command run in this process: only the killed run needs its own."""
    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base="1.3"):
        preprocess.run(compose("preprocess", overrides=_overrides(tiny_world, cache_root)))


def test_killed_preprocessing_is_finished_by_the_next_run(tiny_world, tmp_path):
    killed_root, clean_root = tmp_path / "killed" / "cache", tmp_path / "clean" / "cache"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    command = [sys.executable, "-m", "data.preprocess", *_overrides(tiny_world, killed_root)]
    process = subprocess.Popen(command, cwd=REPO, env=env)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and process.poll() is None:
        if any(killed_root.glob("*/train/shard-*.npz")):  # some shards written, not all
            process.send_signal(signal.SIGKILL)
            break
        time.sleep(0.05)
    process.wait(timeout=60)
    assert process.returncode == -signal.SIGKILL, "preprocessing finished before it could be killed"
    (split_dir,) = killed_root.glob("*/train")
    manifest, bad, targets_ok = verify_split(split_dir)
    assert manifest is None or bad or not targets_ok  # an interrupted split never reads as complete

    _preprocess_in_process(tiny_world, killed_root)
    _preprocess_in_process(tiny_world, clean_root)
    for split in ("train", "train_val", "val"):
        (done,) = killed_root.glob(f"*/{split}")
        (reference,) = clean_root.glob(f"*/{split}")
        manifest, bad, targets_ok = verify_split(done)
        assert manifest is not None and not bad and targets_ok
        with np.load(done / "targets.npz") as a, np.load(reference / "targets.npz") as b:
            assert list(a["tokens"]) == list(b["tokens"])
            np.testing.assert_array_equal(a["gt"], b["gt"])
        shards = sorted(reference.glob("shard-*.npz"))
        assert [s.name for s in shards] == sorted(s.name for s in done.glob("shard-*.npz"))
        for shard in shards:
            with np.load(done / shard.name) as a, np.load(shard) as b:
                assert sorted(a.files) == sorted(b.files)
                for name in b.files:
                    np.testing.assert_array_equal(a[name], b[name])
