"""The field's nuScenes info files, written from official-format tables the way the
field's converters write them, so that the importer is tested on the layouts users have:

- mmdetection3d 0.x (``tools/data_converter/nuscenes_converter.py``): per sample the
  ``./data/nuscenes/...`` paths, quaternion poses, and per camera and sweep the
  ``sensor2lidar_rotation`` / ``_translation`` of ``obtain_sensor2top``, computed here with
  its own row-vector formula (not coocc's matrix code);
- BEVFormer's temporal infos: 0.x plus ``scene_token``, ``can_bus``, ``prev`` / ``next``,
  ``frame_idx`` (no scene name);
- the Occ3D devkit / BEVDet: 0.x plus ``scene_name`` and ``occ_path``;
- mmdetection3d ≥ 1.x (``tools/dataset_converters/update_infos_to_v2.py``, from the 0.x
  file): 4×4 lists, bare file names, seconds, ``lidar2cam`` and the sweeps'
  ``lidar2sensor`` cast to float32; releases differ in whether a sweep keeps
  ``lidar2sensor`` (``with_lidar2sensor``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from coocc.data.nuscenes_tables import quaternion_matrix

PREFIX = "./data/nuscenes"


def _by_token(root: Path, version: str) -> dict[str, dict[str, dict[str, Any]]]:
    return {
        name: {r["token"]: r for r in json.loads((root / version / f"{name}.json").read_text())}
        for name in ("scene", "sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor")
    }


def _sensor2top(
    t: dict[str, Any], sd_token: str, l2e_t: np.ndarray, l2e_r_mat: np.ndarray,
    e2g_t: np.ndarray, e2g_r_mat: np.ndarray,
) -> dict[str, Any]:  # fmt: skip
    """mmdet3d 0.x's obtain_sensor2top: the record of one sensor's data, with the transform
    to the key frame's LiDAR in its row-vector form (points @ R.T + T)."""
    sd = t["sample_data"][sd_token]
    cs = t["calibrated_sensor"][sd["calibrated_sensor_token"]]
    pose = t["ego_pose"][sd["ego_pose_token"]]
    sweep = {
        "data_path": f"{PREFIX}/{sd['filename']}", "type": "lidar", "sample_data_token": sd_token,
        "sensor2ego_translation": cs["translation"], "sensor2ego_rotation": cs["rotation"],
        "ego2global_translation": pose["translation"], "ego2global_rotation": pose["rotation"],
        "timestamp": sd["timestamp"],
    }  # fmt: skip
    l2e_r_s_mat = quaternion_matrix(sweep["sensor2ego_rotation"])
    e2g_r_s_mat = quaternion_matrix(sweep["ego2global_rotation"])
    l2e_t_s = np.asarray(sweep["sensor2ego_translation"])
    e2g_t_s = np.asarray(sweep["ego2global_translation"])
    back = np.linalg.inv(e2g_r_mat).T @ np.linalg.inv(l2e_r_mat).T
    rot = (l2e_r_s_mat.T @ e2g_r_s_mat.T) @ back
    trans = (l2e_t_s @ e2g_r_s_mat.T + e2g_t_s) @ back
    trans -= e2g_t @ back + l2e_t @ np.linalg.inv(l2e_r_mat).T
    sweep["sensor2lidar_rotation"] = rot.T
    sweep["sensor2lidar_translation"] = trans
    return sweep


def mmdet3d_0x(root: Path, version: str, max_sweeps: int = 10) -> dict[str, Any]:
    """``{"infos": [...], "metadata": {"version": ...}}`` as nuscenes_converter writes it."""
    t = _by_token(root, version)
    channel = {c: t["sensor"][r["sensor_token"]]["channel"]
               for c, r in t["calibrated_sensor"].items()}  # fmt: skip
    infos = []
    for scene in sorted(t["scene"].values(), key=lambda s: s["name"]):
        token = scene["first_sample_token"]
        while token:
            sample = t["sample"][token]
            data = {channel[sd["calibrated_sensor_token"]]: sd for sd in t["sample_data"].values()
                    if sd["sample_token"] == token and sd["is_key_frame"]}  # fmt: skip
            lidar = data["LIDAR_TOP"]
            cs = t["calibrated_sensor"][lidar["calibrated_sensor_token"]]
            pose = t["ego_pose"][lidar["ego_pose_token"]]
            l2e_t, e2g_t = np.asarray(cs["translation"]), np.asarray(pose["translation"])
            l2e_r_mat, e2g_r_mat = (
                quaternion_matrix(cs["rotation"]),
                quaternion_matrix(pose["rotation"]),
            )
            info: dict[str, Any] = {
                "lidar_path": f"{PREFIX}/{lidar['filename']}", "token": token, "sweeps": [],
                "cams": {}, "lidar2ego_translation": cs["translation"],
                "lidar2ego_rotation": cs["rotation"], "ego2global_translation": pose["translation"],
                "ego2global_rotation": pose["rotation"], "timestamp": sample["timestamp"],
                "gt_boxes": np.zeros((1, 7)), "gt_names": np.array(["car"]),
                "gt_velocity": np.zeros((1, 2)), "num_lidar_pts": np.array([3]),
                "num_radar_pts": np.array([0]), "valid_flag": np.array([True]),
            }  # fmt: skip
            for cam, sd in sorted(data.items()):
                if cam.startswith("CAM"):
                    rec = _sensor2top(t, sd["token"], l2e_t, l2e_r_mat, e2g_t, e2g_r_mat)
                    rec["type"] = cam
                    calib = t["calibrated_sensor"][sd["calibrated_sensor_token"]]
                    rec["cam_intrinsic"] = np.array(calib["camera_intrinsic"])
                    info["cams"][cam] = rec
            sd = lidar
            while len(info["sweeps"]) < max_sweeps and sd["prev"]:
                info["sweeps"].append(
                    _sensor2top(t, sd["prev"], l2e_t, l2e_r_mat, e2g_t, e2g_r_mat)
                )
                sd = t["sample_data"][sd["prev"]]
            infos.append(info)
            token = sample["next"]
    return {"infos": infos, "metadata": {"version": version}}


def bevformer(root: Path, version: str) -> dict[str, Any]:
    """BEVFormer's temporal infos: the 0.x records with its additions."""
    doc = mmdet3d_0x(root, version)
    t = _by_token(root, version)
    for i, info in enumerate(doc["infos"]):
        sample = t["sample"][info["token"]]
        info.update(scene_token=sample["scene_token"], can_bus=np.zeros(18), prev=sample["prev"],
                    next=sample["next"], frame_idx=i)  # fmt: skip
    return doc


def occ3d_devkit(root: Path, version: str) -> dict[str, Any]:
    """The Occ3D devkit's infos: 0.x plus the scene name and the GT folder."""
    doc = mmdet3d_0x(root, version)
    t = _by_token(root, version)
    for info in doc["infos"]:
        scene = t["scene"][t["sample"][info["token"]]["scene_token"]]
        info["scene_name"] = scene["name"]
        info["occ_path"] = f"{PREFIX}/gts/{scene['name']}/{info['token']}"
    return doc


def _matrix(rotation: Any, translation: Any) -> list[list[float]]:
    """mmdet3d's convert_quaternion_to_matrix."""
    m = np.eye(4)
    m[:3, :3] = quaternion_matrix(rotation)
    m[:3, 3] = translation
    out: list[list[float]] = m.tolist()
    return out


def _lidar2sensor(rot: np.ndarray, trans: np.ndarray) -> list[list[float]]:
    m = np.eye(4)
    m[:3, :3] = rot.T
    m[:3, 3:4] = -1 * np.matmul(rot.T, trans.reshape(3, 1))
    out: list[list[float]] = m.astype(np.float32).tolist()
    return out


def mmdet3d_1x(root: Path, version: str, *, with_lidar2sensor: bool) -> dict[str, Any]:
    """``{"metainfo": ..., "data_list": [...]}`` as update_infos_to_v2 converts the 0.x
    file (``with_lidar2sensor``: the releases whose sweeps keep it)."""
    data_list = []
    for i, old in enumerate(mmdet3d_0x(root, version)["infos"]):
        new: dict[str, Any] = {
            "sample_idx": i, "token": old["token"],
            "ego2global": _matrix(old["ego2global_rotation"], old["ego2global_translation"]),
            "lidar_points": {"num_pts_feats": 5, "lidar_path": Path(old["lidar_path"]).name,
                             "lidar2ego": _matrix(old["lidar2ego_rotation"],
                                                  old["lidar2ego_translation"])},
            "timestamp": old["timestamp"] / 1e6, "lidar_sweeps": [], "images": {},
        }  # fmt: skip
        for s in old["sweeps"]:
            points = {"lidar2ego": _matrix(s["sensor2ego_rotation"], s["sensor2ego_translation"]),
                      "lidar_path": s["data_path"]}  # fmt: skip
            if with_lidar2sensor:
                points["lidar2sensor"] = _lidar2sensor(
                    s["sensor2lidar_rotation"], s["sensor2lidar_translation"]
                )
            new["lidar_sweeps"].append({
                "lidar_points": points, "timestamp": s["timestamp"] / 1e6,
                "ego2global": _matrix(s["ego2global_rotation"], s["ego2global_translation"]),
                "sample_data_token": s["sample_data_token"],
            })  # fmt: skip
        for cam, c in old["cams"].items():
            new["images"][cam] = {
                "img_path": Path(c["data_path"]).name, "cam2img": c["cam_intrinsic"].tolist(),
                "sample_data_token": c["sample_data_token"], "timestamp": c["timestamp"] / 1e6,
                "cam2ego": _matrix(c["sensor2ego_rotation"], c["sensor2ego_translation"]),
                "lidar2cam": _lidar2sensor(
                    c["sensor2lidar_rotation"], c["sensor2lidar_translation"]
                ),
            }  # fmt: skip
        data_list.append(new)
    metainfo = {"categories": {"car": 0}, "dataset": "nuscenes", "version": version,
                "info_version": "1.1"}  # fmt: skip
    return {"metainfo": metainfo, "data_list": data_list}
