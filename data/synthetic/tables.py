"""Simulated scenes -> the 13 nuScenes tables (v1.0 field names)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from data.devkit import TABLES  # the 13 tables the devkit requires
from data.synthetic.scene import FRAMES, SceneTracks  # noqa: F401 (SceneTracks: annotation)
from data.synthetic.tokens import TokenMaker

FIRST_TIMESTAMP = 1533000000000000  # microseconds; scenes are 1000 s apart
FRAME_US = 500000

CATEGORIES = {
    "vehicle.car": "Vehicle designed primarily for personal use.",
    "vehicle.truck": "Vehicles primarily designed to haul cargo.",
    "vehicle.bus.rigid": "Rigid bus.",
    "human.pedestrian.adult": "Adult subcategory.",
}
ATTRIBUTES = {
    "vehicle.moving": "Vehicle is moving.",
    "vehicle.parked": "Vehicle is stationary (usually for longer duration) with no immediate intent to move.",
    "pedestrian.moving": "The human is moving.",
}
VISIBILITY = [("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100")]


@dataclass
class SceneEntry:
    name: str
    split: str
    tracks: SceneTracks


def build_tables(
    scenes: list[SceneEntry], map_tokens: dict[str, str], seed: int
) -> tuple[dict, dict]:
    """All tables and the prediction split {scene name: ["<instance>_<sample>", ...]}."""
    tok = TokenMaker(seed, "tables")
    t: dict[str, list] = {k: [] for k in TABLES}
    cat_tok = {name: tok("category", name) for name in CATEGORIES}
    t["category"] = [
        {"token": cat_tok[n], "name": n, "description": d} for n, d in CATEGORIES.items()
    ]
    att_tok = {name: tok("attribute", name) for name in ATTRIBUTES}
    t["attribute"] = [
        {"token": att_tok[n], "name": n, "description": d} for n, d in ATTRIBUTES.items()
    ]
    t["visibility"] = [
        {"token": k, "level": lv, "description": f"visibility of whole object is {lv}"}
        for k, lv in VISIBILITY
    ]
    sensor = tok("sensor", "LIDAR_TOP")
    t["sensor"] = [{"token": sensor, "channel": "LIDAR_TOP", "modality": "lidar"}]
    calib = tok("calibrated_sensor", 0)
    t["calibrated_sensor"] = [
        {
            "token": calib,
            "sensor_token": sensor,
            "translation": [0.943713, 0.0, 1.84023],
            "rotation": [
                0.7077955119163518,
                -0.006492242056004365,
                0.010646214713995808,
                -0.7063073142877817,
            ],
            "camera_intrinsic": [],
        }
    ]
    logs_of_map: dict[str, list[str]] = {}
    prediction: dict[str, list[str]] = {}
    for si, entry in enumerate(scenes):
        tr = entry.tracks
        log = tok("log", si)
        logs_of_map.setdefault(tr.map_name, []).append(log)
        t["log"].append(
            {
                "token": log,
                "logfile": f"synthetic-{si:04d}",
                "vehicle": "n000",
                "date_captured": "2018-08-01",
                "location": tr.map_name,
            }
        )
        scene_tok = tok("scene", si)
        samples = [tok("sample", si, f) for f in range(FRAMES)]
        base_ts = FIRST_TIMESTAMP + si * 1_000_000_000
        for f, st in enumerate(samples):
            ts = base_ts + f * FRAME_US
            t["sample"].append(
                {
                    "token": st,
                    "timestamp": ts,
                    "prev": samples[f - 1] if f > 0 else "",
                    "next": samples[f + 1] if f + 1 < FRAMES else "",
                    "scene_token": scene_tok,
                }
            )
            sd = tok("sample_data", si, f)
            ego = tok("ego_pose", si, f)
            cx, cy = (round(float(v), 3) for v in tr.centre)
            t["ego_pose"].append(
                {
                    "token": ego,
                    "timestamp": ts,
                    "rotation": [1.0, 0.0, 0.0, 0.0],
                    "translation": [cx, cy, 0.0],
                }
            )
            t["sample_data"].append(
                {
                    "token": sd,
                    "sample_token": st,
                    "ego_pose_token": ego,
                    "calibrated_sensor_token": calib,
                    "timestamp": ts,
                    "fileformat": "pcd",
                    "is_key_frame": True,
                    "height": 0,
                    "width": 0,
                    "filename": f"samples/LIDAR_TOP/synthetic-{si:04d}__LIDAR_TOP__{ts}.pcd.bin",
                    "prev": tok("sample_data", si, f - 1) if f > 0 else "",
                    "next": tok("sample_data", si, f + 1) if f + 1 < FRAMES else "",
                }
            )
        t["scene"].append(
            {
                "token": scene_tok,
                "log_token": log,
                "nbr_samples": FRAMES,
                "first_sample_token": samples[0],
                "last_sample_token": samples[-1],
                "name": entry.name,
                "description": f"synthetic {tr.map_name} scene",
            }
        )
        xy = np.round(tr.xy, 3).tolist()
        z = np.round(tr.size[:, 2] / 2, 3).tolist()
        size = np.round(tr.size, 3).tolist()
        quats = np.round(np.stack([np.cos(tr.yaw / 2), np.sin(tr.yaw / 2)], -1), 6).tolist()
        instances = []
        for a in range(len(tr.category)):
            inst = tok("instance", si, a)
            instances.append(inst)
            anns = [tok("ann", si, a, f) for f in range(FRAMES)]
            t["instance"].append(
                {
                    "token": inst,
                    "category_token": cat_tok[tr.category[a]],
                    "nbr_annotations": FRAMES,
                    "first_annotation_token": anns[0],
                    "last_annotation_token": anns[-1],
                }
            )
            att = [att_tok[tr.attribute[a]]]
            for f in range(FRAMES):
                c, s = quats[a][f]
                t["sample_annotation"].append(
                    {
                        "token": anns[f],
                        "sample_token": samples[f],
                        "instance_token": inst,
                        "visibility_token": "4",
                        "attribute_tokens": att,
                        "translation": [xy[a][f][0], xy[a][f][1], z[a]],
                        "size": size[a],
                        "rotation": [c, 0.0, 0.0, s],
                        "prev": anns[f - 1] if f > 0 else "",
                        "next": anns[f + 1] if f + 1 < FRAMES else "",
                        "num_lidar_pts": 100,
                        "num_radar_pts": 5,
                    }
                )
        prediction[entry.name] = [f"{instances[a]}_{samples[f]}" for a, f in tr.targets]
    for name in sorted(logs_of_map):
        t["map"].append(
            {
                "token": map_tokens[name],
                "log_tokens": logs_of_map[name],
                "category": "semantic_prior",
                "filename": f"maps/{map_tokens[name]}.png",
            }
        )
    return t, prediction
