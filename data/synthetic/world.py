"""generate_world: roads per location, scenes per split, tables, maps, oracle; atomically."""

from __future__ import annotations

import io
import json
import os
import shutil
import struct
import time
import zipfile
import zlib
from pathlib import Path

import numpy as np
from tqdm import tqdm

from common.errors import WorldError
from data.synthetic.presets import CANVAS, PRESETS, Preset
from data.synthetic.tables import SceneEntry, build_tables
from data.synthetic.tokens import TokenMaker

# The devkit, shapely and the simulator are imported where used, so that bad input
# fails in a fraction of a second (importing nuscenes takes seconds).

GENERATOR_VERSION = "1.1"  # 1.1: lateral wander within the lane
VERSION = "v1.0-trainval"
SPLITS = ("train", "train_val", "val")
ORACLE_SPLITS = ("train_val", "val")
NUM_IN_TRAIN_VAL = 200
CHUNK_SCENES = (
    32  # scenes simulated together  # the devkit's first 200 official train scenes form train_val
)


def split_scene_names() -> dict[str, list[str]]:
    """Official scene names available to each prediction split, in the devkit's order."""
    from nuscenes.utils.splits import create_splits_scenes

    scenes = create_splits_scenes()
    return {
        "train": scenes["train"][NUM_IN_TRAIN_VAL:],
        "train_val": scenes["train"][:NUM_IN_TRAIN_VAL],
        "val": scenes["val"],
    }


def _check_args(out, preset, seed, force, oracle_futures) -> tuple[Path, Preset, int]:
    if preset not in PRESETS:
        raise WorldError(f"unknown preset {preset!r}: choose one of {', '.join(PRESETS)}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**32:
        raise WorldError(f"bad seed {seed!r}: it must be an integer in [0, 2**32)")
    futures = PRESETS[preset].oracle_futures if oracle_futures is None else oracle_futures
    if (
        isinstance(futures, bool)
        or not isinstance(futures, (int, np.integer))
        or not 1 <= futures <= 4096
    ):
        raise WorldError(
            f"bad oracle_futures {oracle_futures!r}: it must be an integer in [1, 4096]"
        )
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise WorldError(f"output {out} exists and is a file: pass a folder path")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise WorldError(
            f"output folder {out} exists and is not empty: pass --force (force=True) to replace it"
        )
    return out, PRESETS[preset], int(futures)


def _write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, separators=(",", ":")))


def _tiny_png() -> bytes:
    """A 1x1 grey PNG (the devkit only reads map bitmaps when rendering them)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
        )

    ihdr = struct.pack(">IIBBBBB", 1, 1, 8, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"\x00\x80"))
        + chunk(b"IEND", b"")
    )


def save_npz(path: Path, **arrays: np.ndarray) -> None:
    """Like np.savez_compressed, with fixed zip timestamps so equal inputs give equal bytes."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, arr in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asarray(arr), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, buf.getvalue())


def _origin(map_name: str, rng: np.random.Generator) -> tuple[float, float]:
    return (150.0 + rng.uniform(0, 40), 150.0 + rng.uniform(0, 40))


def _check_in_canvas(net) -> None:
    w, h = CANVAS[net.map_name]
    pts = np.concatenate([p for p in net.road_polygons + net.box_polygons + net.walkways])
    if pts.min() < 1.0 or pts[:, 0].max() > w - 1.0 or pts[:, 1].max() > h - 1.0:
        raise WorldError(
            f"map {net.map_name}: the street network does not fit the official canvas {w} x {h} m"
        )


def generate_world(
    out: str | Path,
    preset: str = "tiny",
    seed: int = 0,
    force: bool = False,
    oracle_futures: int | None = None,
) -> Path:
    """Write a synthetic nuScenes dataroot to `out` and return its path."""
    out, spec, n_futures = _check_args(out, preset, seed, force, oracle_futures)
    t_start = time.perf_counter()
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir()
    except OSError as e:
        blocker = next((p for p in (out.parent, *out.parent.parents) if p.is_file()), None)
        reason = f"{blocker} is a file, not a folder" if blocker else (e.strerror or str(e))
        raise WorldError(
            f"cannot write to {out.parent}: {reason}; choose a writable --out"
        ) from None
    try:
        manifest = _generate_into(tmp, spec, int(seed), n_futures)
        manifest["seconds"] = round(time.perf_counter() - t_start, 2)
        # Timing varies run to run; keep it out of the byte-identical manifest.
        (tmp / "world.json").write_text(
            json.dumps(
                {k: v for k, v in manifest.items() if k != "seconds"}, indent=1, sort_keys=True
            )
        )
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    generate_world.last_summary = manifest  # type: ignore[attr-defined]
    return out


def _generate_into(root: Path, spec: Preset, seed: int, n_futures: int) -> dict:
    from nuscenes.eval.prediction.splits import get_prediction_challenge_split

    from data.synthetic.lane_graph import build_lane_graph
    from data.synthetic.map_writer import build_map_json, empty_map
    from data.synthetic.roads import build_network
    from data.synthetic.scene import SceneSpec, simulate_scenes

    seeds = np.random.SeedSequence([seed, 7])
    map_seeds = dict(zip(spec.maps, seeds.spawn(len(spec.maps))))
    nets, graphs, lane_counts = {}, {}, {}
    map_tokens = {name: TokenMaker(seed, "map")("map", name) for name in CANVAS}
    for name in spec.maps:
        rng = np.random.default_rng(map_seeds[name])
        net = build_network(name, rng, spec.min_extent_m, spec.block_m, _origin(name, rng))
        _check_in_canvas(net)
        nets[name], graphs[name] = net, build_lane_graph(net)
    for name in CANVAS:
        if name in nets:
            m, _ = build_map_json(nets[name], seed)
            net = nets[name]
            lo = np.concatenate(net.box_polygons).min(0)
            hi = np.concatenate(net.box_polygons).max(0)
            lane_counts[name] = {
                "lanes": len(m["lane"]),
                "lane_connectors": len(m["lane_connector"]),
                "intersections": sum(k.startswith("intersection") for k in net.node_kind),
                "extent_m": [round(float(v), 1) for v in hi - lo],
                "stop_lines": len(m["stop_line"]),
                "ped_crossings": len(m["ped_crossing"]),
                "carparks": len(m["carpark_area"]),
            }
        else:
            m = empty_map(name)
        _write_json(root / "maps" / "expansion" / f"{name}.json", m)
    for name in sorted(nets):
        (root / "maps" / f"{map_tokens[name]}.png").write_bytes(_tiny_png())

    names = split_scene_names()
    jobs = []
    for split in SPLITS:
        n = spec.scenes[split]
        if n > len(names[split]):
            raise WorldError(
                f"preset {spec.name}: {n} {split} scenes but only {len(names[split])} official names"
            )
        jobs += [(split, names[split][i]) for i in range(n)]
    scene_seeds = seeds.spawn(len(jobs))
    # Scenes of one split and map are simulated together, in chunks (vectorised).
    chunks: dict[tuple[str, str], list[int]] = {}
    for i, (split, _) in enumerate(jobs):
        chunks.setdefault((split, spec.maps[i % len(spec.maps)]), []).append(i)
    work = []
    for (split, map_name), idx in chunks.items():
        for c in range(0, len(idx), CHUNK_SCENES):
            work.append((split, map_name, idx[c : c + CHUNK_SCENES]))
    chunk_seeds = np.random.SeedSequence([seed, 11]).spawn(len(work))
    tracks: dict[int, object] = {}
    for (split, map_name, idx), cs in tqdm(
        list(zip(work, chunk_seeds)), desc="scene chunks", disable=None, leave=False
    ):
        net, g = nets[map_name], graphs[map_name]
        junctions = np.flatnonzero([k.startswith("intersection") for k in net.node_kind])
        specs = []
        for i in idx:
            rng = np.random.default_rng(scene_seeds[i])
            centre = (
                net.nodes[rng.choice(junctions)]
                if len(junctions)
                else net.nodes[rng.integers(len(net.nodes))]
            )
            specs.append(
                SceneSpec(
                    centre=centre,
                    n_vehicles=spec.vehicles,
                    n_parked=spec.parked,
                    n_pedestrians=spec.pedestrians,
                    radius=spec.spawn_radius_m,
                    target_radius=spec.target_radius_m,
                    n_targets=spec.targets_per_scene[split],
                    oracle_futures=n_futures if split in ORACLE_SPLITS else 0,
                    rng=rng,
                )
            )
        for i, tr in zip(idx, simulate_scenes(g, net, specs, np.random.default_rng(cs))):
            tracks[i] = tr
    entries = [SceneEntry(name, split, tracks[i]) for i, (split, name) in enumerate(jobs)]

    tables, prediction = build_tables(entries, map_tokens, seed)
    for table, records in tables.items():
        _write_json(root / VERSION / f"{table}.json", records)
    _write_json(root / "maps" / "prediction" / "prediction_scenes.json", prediction)

    (root / "oracle").mkdir()
    counts, speeds = {}, []
    for split in SPLITS:
        order = get_prediction_challenge_split(split, str(root))
        counts[split] = len(order)
        if split not in ORACLE_SPLITS:
            continue
        rows = {}
        for e in entries:
            if e.split != split or e.tracks.oracle is None:
                continue
            for tokn, fut in zip(prediction[e.name], e.tracks.oracle):
                rows[tokn] = fut
        futures = (
            np.stack([rows[k] for k in order])
            if order
            else np.zeros((0, n_futures, 12, 2), np.float32)
        )
        save_npz(
            root / "oracle" / f"{split}.npz", tokens=np.array(order, dtype=str), futures=futures
        )
    for e in entries:
        speeds.extend(e.tracks.speed.tolist())
    speeds = np.array(speeds)
    return {
        "generator": "data.synthetic",
        "generator_version": GENERATOR_VERSION,
        "preset": spec.name,
        "seed": seed,
        "version": VERSION,
        "oracle_futures": n_futures,
        "maps": lane_counts,
        "scenes": {s: spec.scenes[s] for s in SPLITS},
        "targets": counts,
        "annotations": len(tables["sample_annotation"]),
        "target_speed_mps": {
            "mean": round(float(speeds.mean()), 2) if len(speeds) else 0.0,
            "p10": round(float(np.percentile(speeds, 10)), 2) if len(speeds) else 0.0,
            "p50": round(float(np.percentile(speeds, 50)), 2) if len(speeds) else 0.0,
            "p90": round(float(np.percentile(speeds, 90)), 2) if len(speeds) else 0.0,
        },
    }


def ensure_world(
    dataroot: str | Path, preset: str = "demo", seed: int = 0, oracle_futures: int | None = None
) -> Path:
    """Return `dataroot`, generating the world there first when it is missing.

    An existing world must match the request (preset, seed, oracle futures, generator
    version); anything else there is an error rather than silently reused or replaced.
    """
    root = Path(dataroot)
    manifest = root / "world.json"
    if not manifest.is_file():
        return generate_world(root, preset, seed, force=False, oracle_futures=oracle_futures)
    _, spec, futures = _check_args(root, preset, seed, True, oracle_futures)
    have = json.loads(manifest.read_text())
    want = {
        "preset": spec.name,
        "seed": int(seed),
        "oracle_futures": futures,
        "generator_version": GENERATOR_VERSION,
    }
    diff = {k: have.get(k) for k, v in want.items() if have.get(k) != v}
    if diff:
        raise WorldError(
            f"{manifest} describes a different world ({diff}, wanted {want}): "
            "delete the folder or point data.dataroot elsewhere"
        )
    return root
