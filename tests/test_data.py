"""The datamodule and its cache on the tiny synthetic world, checked against the devkit."""

from __future__ import annotations

import contextlib
import io
import json
import logging
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from common.errors import DataError
from data.augment import EpochSampler, RandomFlip
from data.batch import CANDIDATES, FUTURE_STEPS, HISTORY_STEPS, SceneBatch
from data.cache.build import build_split
from data.cache.format import sha256_file
from data.datamodule import NuScenesDataModule
from data.dataset import collate_scenes
from data.devkit import check_dataroot, load_map, split_tokens
from data.sample_decode import vector_labels


@pytest.fixture(scope="module")
def devkit(tiny_world):
    from nuscenes import NuScenes
    from nuscenes.prediction import PredictHelper

    with contextlib.redirect_stdout(io.StringIO()):
        nusc = NuScenes("v1.0-trainval", dataroot=str(tiny_world), verbose=False)
    return nusc, PredictHelper(nusc)


def _quat(yaw: float) -> list[float]:
    return [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]


def _first_batch(dm: NuScenesDataModule, split: str = "val") -> SceneBatch:
    return next(iter(dm.predict_dataloader(split)))


def test_samples_match_the_devkit(tiny_datamodule, devkit):
    from nuscenes.prediction.helper import convert_local_coords_to_global

    _, helper = devkit
    ds = tiny_datamodule.dataset("val")
    with np.load(tiny_datamodule.targets_path("val"), allow_pickle=False) as z:
        targets = {k: z[k] for k in z.files}
    for i in range(0, len(ds), max(1, len(ds) // 10)):
        rec = ds.record(i)
        inst, samp = rec["token"].split("_")
        expected = helper.get_future_for_agent(inst, samp, 6, in_agent_frame=True)
        np.testing.assert_allclose(rec["gt"], expected[:FUTURE_STEPS], atol=1e-4)
        # the stored pose takes the agent-frame gt back to the global gt (devkit inverse)
        x, y, yaw = rec["pose"]
        back = convert_local_coords_to_global(rec["gt"].astype(float), (x, y, 0.0), _quat(yaw))
        np.testing.assert_allclose(back, targets["gt"][i], atol=1e-3)
        assert targets["tokens"][i] == rec["token"]
        # history: oldest first, now at the origin, past positions as the devkit's
        past = helper.get_past_for_agent(inst, samp, 2, in_agent_frame=True)
        assert rec["hist_mask"][-1] and np.allclose(rec["hist"][-1, :2], 0.0, atol=1e-6)
        n = len(past)
        assert rec["hist_mask"].sum() == n + 1
        if n:
            np.testing.assert_allclose(
                rec["hist"][HISTORY_STEPS - 1 - n : -1, :2], past[::-1], atol=1e-4
            )
            speed = helper.get_velocity_for_agent(inst, samp)
            accel = np.nan_to_num(helper.get_acceleration_for_agent(inst, samp))
            turn = np.nan_to_num(helper.get_heading_change_rate_for_agent(inst, samp))
            np.testing.assert_allclose(
                rec["hist"][-1, 2:], [speed, accel, turn], rtol=1e-4, atol=1e-4
            )
        assert np.all(rec["hist"][~rec["hist_mask"]] == 0)


def test_batches_are_consistent_scene_batches(tiny_datamodule):
    b = _first_batch(tiny_datamodule)
    assert isinstance(b, SceneBatch)
    B = b.size
    assert b.hist.shape == (B, HISTORY_STEPS, 5) and b.gt.shape == (B, FUTURE_STEPS, 2)
    assert b.cand.shape == (B, CANDIDATES, 50, 2) and len(b.tokens) == B == len(b.map_names)
    for vec, n in [
        (b.agents_batch, len(b.agents)),
        (b.lanes_batch, len(b.lanes)),
        (b.vec_batch, len(b.vec)),
    ]:
        assert len(vec) == n and (vec.diff() >= 0).all() and vec.min() >= 0 and vec.max() < B
    lanes_per_sample = torch.bincount(b.lanes_batch, minlength=B)
    assert (lanes_per_sample > 0).all()
    for ei in (b.succ_edge_index, b.prox_edge_index):
        assert ei.shape[0] == 2 and ei.numel() > 0
        assert ei.min() >= 0 and ei.max() < len(b.lanes)
        # offsets are right: an edge never joins two samples
        assert (b.lanes_batch[ei[0]] == b.lanes_batch[ei[1]]).all()
    al = b.agent_lane_edge_index
    assert al.numel() > 0 and al[0].max() < len(b.agents) and al[1].max() < len(b.lanes)
    assert (b.agents_batch[al[0]] == b.lanes_batch[al[1]]).all()
    assert b.lanes_mask.any(dim=1).all()
    # everything is cropped to the extent x in [-50, 50], y in [-20, 80]
    for xy in (b.lanes[b.lanes_mask][:, :2], b.agents[:, -1, :2]):
        assert (xy[:, 0].abs() <= 50 + 1e-3).all() and (xy[:, 1] >= -20 - 1e-3).all()
        assert (xy[:, 1] <= 80 + 1e-3).all()
    # every sample has start nodes, a valid candidate label and one vector per future step
    assert (torch.bincount(b.lanes_batch[b.lane_is_start], minlength=B) > 0).all()
    assert b.cand_mask[torch.arange(B), b.cand_label].all()
    per_step = torch.zeros(B, FUTURE_STEPS).index_add_(0, b.vec_batch, b.vec_label.float())
    assert (per_step == 1).all()
    # the labelled candidate is close to the future; visited lanes start near the target
    err = (
        (b.cand[torch.arange(B), b.cand_label][:, None] - b.gt[:, :, None]).norm(dim=-1).min(-1)[0]
    )
    assert err.mean() < 3.0
    assert (b.lane_visit >= 0).any()
    assert b.agents_type.max() <= 1 and b.agents_mask[:, -1].all()


def test_cache_key_follows_sample_settings(tiny_datamodule, tiny_world):
    common = dict(
        dataroot=str(tiny_world), cache_root=str(tiny_datamodule.cache_root), shard_size=64
    )
    same = NuScenesDataModule(**common, batch_size=3, num_workers=1, flip_prob=0.0)
    assert same.cache_hash == tiny_datamodule.cache_hash  # loader settings do not change samples
    other = NuScenesDataModule(**common, sample={"proximal_radius": 3.0})
    assert other.cache_hash != tiny_datamodule.cache_hash
    wider = NuScenesDataModule(**common, sample={"extent": [-60, 60, -20, 80]})
    assert wider.cache_hash not in (tiny_datamodule.cache_hash, other.cache_hash)


def test_tampered_shard_is_detected_and_rebuilt(tiny_datamodule, tmp_path, caplog):
    dm = tiny_datamodule
    copy = tmp_path / dm.cache_hash
    shutil.copytree(dm.key_dir, copy)
    manifest = json.loads((copy / "val" / "manifest.json").read_text())
    shard = copy / "val" / manifest["shards"][0]["file"]
    original = shard.read_bytes()
    shard.write_bytes(original[: len(original) // 2])  # truncated
    with caplog.at_level(logging.WARNING):
        rebuilt = build_split(
            dm.dataroot,
            dm.version,
            "val",
            copy,
            dm.settings,
            shard_size=dm.shard_size,
            workers=1,
            progress=False,
        )
    assert any("failed its checksum" in r.getMessage() for r in caplog.records)
    assert sha256_file(shard) == rebuilt["shards"][0]["sha256"] == manifest["shards"][0]["sha256"]
    assert rebuilt["counts"] == manifest["counts"]
    # a tampered shared map table is rebuilt too, bit for bit
    table = next((copy / "maps").glob("*.npz"))
    good = table.read_bytes()
    table.write_bytes(good[:-100] + bytes(100))
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        build_split(
            dm.dataroot, dm.version, "val", copy, dm.settings, shard_size=dm.shard_size, workers=1
        )
    assert any("map table" in r.getMessage() for r in caplog.records)
    assert table.read_bytes() == good


def test_skip_errors_counts_and_lists_bad_samples(tiny_world, tmp_path):
    world = tmp_path / "world"
    shutil.copytree(tiny_world, world)
    scenes_path = world / "maps" / "prediction" / "prediction_scenes.json"
    scenes = json.loads(scenes_path.read_text())
    val = split_tokens(world, "val")
    scene = next(s for s, toks in scenes.items() if val[0] in toks)
    bogus = "nosuchinstance_" + val[0].split("_")[1]
    scenes[scene] = [bogus] + scenes[scene]
    scenes_path.write_text(json.dumps(scenes))
    kw = dict(
        dataroot=str(world),
        cache_root=str(tmp_path / "cache"),
        preprocess_workers=1,
        progress=False,
    )
    with pytest.raises(DataError, match=bogus):
        NuScenesDataModule(**kw).build_cache("val")
    manifest = NuScenesDataModule(**kw, skip_errors=True).build_cache("val")
    assert manifest["counts"]["skipped"] == 1 and manifest["skipped"][0]["token"] == bogus
    assert manifest["counts"]["samples"] == manifest["counts"]["tokens"] - 1 == len(val)


def test_target_with_empty_past_is_kept(tiny_world, tmp_path):
    world = tmp_path / "world"
    shutil.copytree(tiny_world, world)
    token = split_tokens(world, "val")[0]
    inst, samp = token.split("_")
    path = world / "v1.0-trainval" / "sample_annotation.json"
    anns = json.loads(path.read_text())
    for a in anns:  # the target's track now starts at this sample
        if a["instance_token"] == inst and a["sample_token"] == samp:
            a["prev"] = ""
    path.write_text(json.dumps(anns))
    dm = NuScenesDataModule(
        dataroot=str(world),
        cache_root=str(tmp_path / "cache"),
        preprocess_workers=1,
        progress=False,
    )
    dm.build_cache("val")
    ds = dm.dataset("val")
    rec = ds.record(dm.tokens("val").index(token))
    assert rec["hist_mask"].tolist() == [False] * (HISTORY_STEPS - 1) + [True]
    assert np.all(rec["hist"] == 0)  # position 0 (now) and NaN speed/accel/yaw rate -> 0
    assert len(ds) == len(split_tokens(world, "val"))


def test_per_device_batch_size_under_ddp():
    class FakeTrainer:
        world_size = 4

    dm = NuScenesDataModule(dataroot="unused", batch_size=64)
    assert dm.per_device_batch_size == 64
    dm.trainer = FakeTrainer()
    assert dm.per_device_batch_size == 16


def test_targets_file(tiny_datamodule, tiny_world):
    for split in ("train", "train_val", "val"):
        with np.load(tiny_datamodule.targets_path(split), allow_pickle=False) as z:
            t = {k: z[k] for k in z.files}
        A = len(t["tokens"])
        assert t["tokens"].dtype.kind == "U" and t["map_name"].dtype.kind == "U"
        assert t["gt"].shape == (A, FUTURE_STEPS, 2) and t["pose"].shape == (A, 3)
        assert list(t["tokens"]) == tiny_datamodule.tokens(split) == split_tokens(tiny_world, split)
        assert len(tiny_datamodule.dataset(split)) == A
        oracle = Path(tiny_world) / "oracle" / f"{split}.npz"
        if oracle.is_file():
            with np.load(oracle, allow_pickle=False) as z:
                where = {str(k): i for i, k in enumerate(z["tokens"])}
                np.testing.assert_array_equal(
                    t["oracle"], z["futures"][[where[k] for k in t["tokens"]]]
                )
        else:
            assert "oracle" not in t


def test_targets_read_through_the_devkit_equal_the_caches(tiny_datamodule, tiny_world, tmp_path):
    """data.split_targets: a cached split's targets file, else the same arrays read straight
    through the devkit (for prediction files scored without building samples)."""
    from data.split_targets import split_targets

    cached, how = split_targets(tiny_world, "v1.0-trainval", "val", tiny_datamodule.key_dir)
    assert how == "cache" and cached.path == tiny_datamodule.targets_path("val")
    alone, how = split_targets(tiny_world, "v1.0-trainval", "val", tmp_path / "key")
    assert how == "built" and alone.path == tmp_path / "key" / "targets" / "val" / "targets.npz"
    assert alone.tokens == cached.tokens and alone.map_name == cached.map_name
    for field in ("gt", "pose", "oracle"):
        np.testing.assert_array_equal(getattr(alone, field), getattr(cached, field), err_msg=field)
    assert split_targets(tiny_world, "v1.0-trainval", "val", tmp_path / "key")[1] == "reused"


def test_predict_order_matches_targets(tiny_datamodule):
    tokens = [tok for b in tiny_datamodule.predict_dataloader("train_val") for tok in b.tokens]
    assert tokens == tiny_datamodule.tokens("train_val")


def test_flips_only_in_training(tiny_datamodule):
    dm = tiny_datamodule
    train = dm.train_dataloader().dataset
    assert isinstance(train, RandomFlip) and train.prob == dm.flip_prob > 0
    sampler = dm.train_dataloader().sampler
    assert isinstance(sampler, EpochSampler) and sampler.prob == dm.flip_prob
    for loader in (dm.val_dataloader(), dm.test_dataloader(), dm.predict_dataloader("train")):
        assert not isinstance(loader.dataset, RandomFlip)
    ds = dm.dataset("val")
    plain = collate_scenes([ds[i] for i in range(4)])
    flipped = collate_scenes([RandomFlip(ds, 1.0)[(i, True)] for i in range(4)])
    assert torch.equal(flipped.hist[..., 0], -plain.hist[..., 0])
    assert torch.equal(flipped.hist[..., 1], plain.hist[..., 1])
    assert torch.equal(flipped.hist[..., 4], -plain.hist[..., 4])
    assert torch.equal(flipped.gt[..., 0], -plain.gt[..., 0])
    assert torch.equal(flipped.lanes[..., 0], -plain.lanes[..., 0])
    assert torch.equal(flipped.lanes[..., 2], -plain.lanes[..., 2])
    assert torch.equal(flipped.cand[..., 0], -plain.cand[..., 0])
    assert torch.equal(flipped.vec[..., 2], plain.vec[..., 3])
    assert torch.equal(flipped.vec[..., 5], -plain.vec[..., 5])
    assert torch.equal(flipped.agents[..., 0], -plain.agents[..., 0])
    assert torch.equal(flipped.cand_label, plain.cand_label)
    # labels stay right after the mirror: recomputed on the flipped sample they agree
    sample = RandomFlip(ds, 1.0)[(0, True)]
    relabel = vector_labels(sample.vec.numpy(), sample.gt[0].numpy())
    assert np.array_equal(relabel, sample.vec_label.numpy())
    assert not torch.equal(ds[0].gt, sample.gt)  # the shared sample itself is not flipped


def test_training_order_and_flips_depend_on_seed_and_epoch_only():
    sampler = EpochSampler(50, prob=0.5, seed=3)
    first = list(sampler)
    torch.manual_seed(123)  # the global RNG plays no part
    assert list(sampler) == first
    assert sorted(i for i, _ in first) == list(range(50)) and 5 < sum(f for _, f in first) < 45
    sampler.set_epoch(1)
    assert list(sampler) != first
    sampler.set_epoch(0)
    assert list(sampler) == first and list(EpochSampler(50, 0.5, seed=4)) != first


def test_bad_input_errors(tmp_path, tiny_world):
    with pytest.raises(DataError, match="does not exist"):
        check_dataroot(tmp_path / "nope", "v1.0-trainval")
    with pytest.raises(DataError, match="version folder"):
        check_dataroot(tmp_path, "v1.0-trainval")
    (tmp_path / "v1.0-trainval").mkdir()
    with pytest.raises(DataError, match="category.json is missing"):
        check_dataroot(tmp_path, "v1.0-trainval")
    world = tmp_path / "world"
    shutil.copytree(tiny_world, world)
    with pytest.raises(DataError, match="rejected by the devkit"):
        load_map(world, "atlantis")
    with pytest.raises(DataError, match="map expansion file .*boston-seaport.json is missing"):
        for f in (world / "maps" / "expansion").glob("*.json"):
            f.unlink()
        load_map(world, "boston-seaport")
    scenes = world / "maps" / "prediction" / "prediction_scenes.json"
    scenes.write_text("{}")
    with pytest.raises(DataError, match="has no targets"):
        split_tokens(world, "val")
    scenes.unlink()
    with pytest.raises(DataError, match="prediction_scenes.json is missing"):
        check_dataroot(world, "v1.0-trainval")


def test_preprocess_cli_reports_bad_input_in_one_line(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "data.preprocess",
            "data=nuscenes",
            f"data.dataroot={tmp_path}/missing",
            f"paths.root={tmp_path}",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("data.preprocess: error: dataroot")
    assert "missing" in lines[0]


def test_lane_graph_follows_the_devkit_map(tiny_datamodule, tiny_world):
    from data.lane_graph import wrap_angle

    (name, table), *_ = tiny_datamodule.dataset("val").maps.items()
    nusc_map = load_map(Path(tiny_world), name)
    first = {}
    for sg in range(table.num_segments):
        first.setdefault(str(table.lane_tokens[table.seg_lane[sg]]), sg)
    for lane, token in enumerate(table.lane_tokens[:40]):
        token = str(token)
        segs = np.nonzero(table.seg_lane == lane)[0]
        assert (table.seg_len[segs] <= 20).all()
        poses = np.concatenate([table.seg_xy[s, : table.seg_len[s]] for s in segs])
        ref = np.asarray(nusc_map.discretize_lanes([token], 1.0)[token])[:, :2]
        # same centreline at 1 m (the devkit repeats the joint of consecutive arcline paths)
        assert np.abs(np.linalg.norm(np.diff(poses, axis=0), axis=1) - 1.0).max() < 0.35
        assert np.linalg.norm(poses[[0, -1]] - ref[[0, -1]], axis=1).max() < 1e-6
        expected = {first[o] for o in nusc_map.get_outgoing_lane_ids(token) if o in first}
        assert set(table.successors(segs[-1]).tolist()) == expected
    a, b = table.prox
    assert len(a) and set(zip(a.tolist(), b.tolist())) == set(zip(b.tolist(), a.tolist()))
    succ = set(zip(*table.succ.tolist()))
    for i, j in list(zip(a.tolist(), b.tolist()))[:200]:
        assert (i, j) not in succ and (j, i) not in succ and i != j
        pi, pj = table.seg_xy[i, : table.seg_len[i]], table.seg_xy[j, : table.seg_len[j]]
        assert np.linalg.norm(pi[:, None] - pj[None], axis=-1).min() <= 4.0
        yi, yj = (table.seg_yaw[k, : table.seg_len[k]] for k in (i, j))
        mean = [np.arctan2(np.sin(y).sum(), np.cos(y).sum()) for y in (yi, yj)]
        assert abs(wrap_angle(mean[0] - mean[1])) <= np.pi / 4 + 1e-6
    # stop lines and crossings of the map mark some poses; connectors are intersections
    assert table.seg_flags[..., 1].any() and table.lane_intersection.any()


def test_loading_a_split_reads_and_hashes_each_file_once(tiny_datamodule, monkeypatch):
    """setup() checks every shard, map table and targets file exactly once (and keeps the
    bytes it checked), instead of hashing a shard to verify it and again to load it."""
    import data.cache.maps as maps
    import data.cache.verify as verify

    seen: list[str] = []

    def spy(module, name):
        real = getattr(module, name)

        def counted(path, *args):
            seen.append(str(path))
            return real(path, *args)

        monkeypatch.setattr(module, name, counted)

    spy(verify, "read_verified_npz")
    spy(verify, "sha256_file")
    spy(maps, "read_verified_npz")
    dm = NuScenesDataModule(
        dataroot=str(tiny_datamodule.dataroot),
        cache_root=str(tiny_datamodule.cache_root),
        shard_size=tiny_datamodule.shard_size,
        progress=False,
    )
    dm.setup()
    files = [str(p) for p in dm.key_dir.rglob("*.npz")]
    assert sorted(seen) == sorted(files)  # every cache file, each once
    assert len(dm.dataset("train")) > 0
