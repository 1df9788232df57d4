#!/usr/bin/env python3
"""Import a local mirror of NVIDIA's PhysicalAI-AV dataset into lcdrive shards.

    python3 scripts/import_physicalai.py MIRROR --out data/pai [--config configs/demo.toml]
        [--set camera.width=64 ...] [--clips ID,ID] [--chunks 0,1] [--splits train,val]
        [--limit N] [--t0 5.1|events] [--resize crop|stretch] [--no-cameras]
        [--drivable DIR] [--scenario heuristic|general] [--workers N]

Reads the published layout (features.csv, clip_index.parquet, metadata/feature_presence.parquet,
per-chunk camera / egomotion / obstacle.offline zips, calibration/vehicle_dimensions parquets,
reasoning/ood_reasoning.parquet) directly with pyarrow, zipfile and PyAV. The official devkit
(PyPI `physical-ai-av` 0.2.3) is not imported: it pulls in huggingface-hub and pandas and only
wraps these same calls, so its interpolation is reimplemented here exactly, from
`physical_ai_av/utils/interpolation.py`:
  rotation:    scipy.spatial.transform.Slerp over the egomotion samples,
  translation: scipy.interpolate.CubicSpline(..., extrapolate=False),
  both on timestamps relative to the first sample; no extrapolation (a window the egomotion
  does not cover skips the clip).
Frame selection follows `physical_ai_av/video.py`: the last frame whose timestamp is at or
before each requested time (searchsorted(right) - 1), requested times inside the timestamp range.

Each sample (t0 = 5.1 s by default, or each event of the reasoning table with `--t0 events`):
- ego history t0-1.5 .. t0 (16) and future t0+0.1 .. t0+6.4 (64) in rig(t0): x, y, yaw from the
  interpolated pose; speed and longitudinal accel from the translation spline's derivatives
  projected on the heading (frame-free: no assumption about the frame of vx/ax); yaw rate =
  curvature x speed.
- obstacles: each row lives in rig(reference_frame_timestamp_us); it is moved to the anchor frame
  with the egomotion pose at that time and on to rig(t0). Per track, the 80-step 10 Hz grid is
  filled by linear interpolation between observations (yaw unwrapped), never extrapolated and
  never across a gap longer than --max-gap-s; valid=0 elsewhere. vx, vy are the slope of that
  interpolant (rig(t0) frame). Tracks whose box overlaps the ego footprint at t0 are the
  autolabeller's ego self-labels and are dropped. The nearest `data.max_agents` tracks are kept.
- cameras camera_front_wide_120fov and camera_front_tele_30fov: `camera.frames` frames at
  t0-(F-1)*0.1 .. t0, resized to camera.width x camera.height (centre crop to the aspect, or
  stretch).
- ego dimensions from calibration/vehicle_dimensions; CoC text from the reasoning table (`coc`
  or `cot` key); an optional drivable area from --drivable DIR/<clip_id>.json; split from
  clip_index's `split` column.
Clips that cannot be imported are skipped with a reason, listed and counted in
OUT/import_report.json and on stdout; none is dropped silently.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import multiprocessing as mp
import re
import sys
import time
import tomllib
import zipfile
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from scipy.interpolate import CubicSpline, make_interp_spline
from scipy.spatial.transform import Rotation, Slerp

sys.path.insert(0, str(Path(__file__).resolve().parent))
import lcdrive_shards as ls  # noqa: E402

GENERATOR = "lcdrive-import-physicalai"
CAMERAS = ["camera_front_wide_120fov", "camera_front_tele_30fov"]
US = 1_000_000
DT_US = 100_000

# The dataset's lower-case obstacle classes -> lcdrive's AgentClass. Anything not listed is Other
# (and counted per label in the report, so a new class name is visible).
CLASS_MAP = {
    "automobile": ls.VEHICLE,
    "car": ls.VEHICLE,
    "van": ls.VEHICLE,
    "other_vehicle": ls.VEHICLE,
    "heavy_truck": ls.TRUCK,
    "truck": ls.TRUCK,
    "bus": ls.TRUCK,
    "trailer": ls.TRUCK,
    "construction_vehicle": ls.TRUCK,
    "person": ls.PEDESTRIAN,
    "pedestrian": ls.PEDESTRIAN,
    "stroller": ls.PEDESTRIAN,
    "rider": ls.CYCLIST,
    "cyclist": ls.CYCLIST,
    "bicycle": ls.CYCLIST,
    "bicycle_with_rider": ls.CYCLIST,
    "motorcycle": ls.CYCLIST,
    "motorcycle_with_rider": ls.CYCLIST,
    "protruding_object": ls.STATIC,
    "traffic_cone": ls.STATIC,
    "cone": ls.STATIC,
    "barrier": ls.STATIC,
    "debris": ls.STATIC,
    "animal": ls.OTHER,
}

# Defaults of the lcdrive config keys the importer reads (src/config.rs).
CONFIG_DEFAULTS = {
    "seed": 0,
    "camera.width": 64,
    "camera.height": 40,
    "camera.frames": 2,
    "data.shard_size": 64,
    "data.max_agents": 32,
}


class Skip(Exception):
    """A clip that cannot be imported: `reason` is a short code, `detail` names file and field."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


# ----------------------------------------------------------------------------------------------
# Config


def load_config(path: str | None, sets: list[str]) -> dict:
    table = {}
    if path:
        with open(path, "rb") as f:
            table = tomllib.load(f)
    for s in sets:
        if "=" not in s:
            raise SystemExit(f"--set `{s}`: expected KEY=VALUE")
        key, raw = s.split("=", 1)
        if key.strip() not in CONFIG_DEFAULTS:  # a typo must not be ignored silently
            raise SystemExit(f"--set `{s}`: the importer reads only {', '.join(CONFIG_DEFAULTS)}")
        try:
            val = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            val = raw
        cur = table
        parts = key.strip().split(".")
        for p in parts[:-1]:
            cur = cur.setdefault(p, {})
        cur[parts[-1]] = val
    out = {}
    for key, default in CONFIG_DEFAULTS.items():
        cur = table
        for p in key.split("."):
            cur = cur.get(p, {}) if isinstance(cur, dict) else {}
        val = cur if not isinstance(cur, dict) else default
        if not isinstance(val, int) or isinstance(val, bool):
            raise SystemExit(f"config {path or '<defaults>'}: key `{key}`: expected an integer, got {val!r}")
        out[key] = val
    if out["camera.width"] < 8 or out["camera.height"] < 8:
        raise SystemExit("key `camera.width`: camera must be at least 8x8 pixels")
    if not 1 <= out["camera.frames"] <= 16:
        raise SystemExit("key `camera.frames`: must be in 1..=16")
    if out["data.shard_size"] < 1 or out["data.max_agents"] < 1:
        raise SystemExit("key `data.shard_size` / `data.max_agents`: must be > 0")
    return out


# ----------------------------------------------------------------------------------------------
# The mirror's tables


def read_table(path: Path, what: str) -> dict[str, list]:
    if not path.is_file():
        raise SystemExit(f"{path}: missing ({what})")
    try:
        return pq.read_table(path).to_pydict()
    except Exception as e:  # pyarrow raises several types for a bad file
        raise SystemExit(f"{path}: not a readable parquet file ({what}): {e}")


def clip_ids_of(table: dict, path: Path) -> list[str]:
    for col in ("clip_id", "__index_level_0__"):
        if col in table:
            return [str(c) for c in table[col]]
    raise SystemExit(f"{path}: no `clip_id` column")


def need_cols(table: dict, cols, where: str) -> None:
    missing = [c for c in cols if c not in table]
    if missing:
        raise SystemExit(f"{where}: missing column(s) {', '.join(missing)}")


class Mirror:
    def __init__(self, root: Path):
        self.root = Path(root)
        fpath = self.root / "features.csv"
        if not fpath.is_file():
            raise SystemExit(f"{fpath}: missing (is {self.root} a PhysicalAI-AV mirror?)")
        self.features: dict[str, dict] = {}
        with open(fpath, newline="") as f:
            for row in csv.DictReader(f):
                for col in ("feature", "chunk_path"):
                    if col not in row:
                        raise SystemExit(f"{fpath}: missing column `{col}`")
                zipped = row.get("clip_files_in_zip") or ""
                try:
                    members = json.loads(zipped) if zipped.strip() else None
                except json.JSONDecodeError as e:
                    raise SystemExit(f"{fpath}: feature {row['feature']}: clip_files_in_zip is not JSON: {e}")
                self.features[row["feature"]] = {"chunk_path": row["chunk_path"], "members": members}
        cpath = self.root / "clip_index.parquet"
        ci = read_table(cpath, "clip index")
        need_cols(ci, ("chunk", "split"), str(cpath))
        self.clips = clip_ids_of(ci, cpath)
        self.chunk = {c: int(k) for c, k in zip(self.clips, ci["chunk"])}
        self.split = {c: str(s) for c, s in zip(self.clips, ci["split"])}
        ppath = self.root / "metadata" / "feature_presence.parquet"
        fp = read_table(ppath, "feature presence")
        ids = clip_ids_of(fp, ppath)
        self.presence = {
            col: dict(zip(ids, vals))
            for col, vals in fp.items()
            if col not in ("clip_id", "__index_level_0__")
        }
        # Read so that a broken metadata table is reported, though nothing here needs its columns.
        read_table(self.root / "metadata" / "data_collection.parquet", "data collection")
        self.events = self._read_reasoning()

    def _read_reasoning(self) -> dict[str, list[tuple[int, str | None]]]:
        path = self.root / "reasoning" / "ood_reasoning.parquet"
        if not path.is_file():
            return {}
        t = read_table(path, "reasoning")
        need_cols(t, ("events",), str(path))
        out = {}
        for cid, evs in zip(clip_ids_of(t, path), t["events"]):
            if isinstance(evs, str):  # some exports store the list as a JSON string
                evs = json.loads(evs)
            lst = []
            for ev in evs or []:
                ts = ev.get("event_start_timestamp")
                if ts is None:
                    continue
                # NVIDIA's recipes read `cot`, the released file is reported to say `coc`.
                text = ev.get("coc")
                if text is None:
                    text = ev.get("cot")
                lst.append((int(ts), text))
            out[cid] = sorted(lst, key=lambda e: e[0])
        return out

    def feature_file(self, feature: str, chunk: int) -> Path:
        if feature not in self.features:
            raise Skip("feature_unknown", f"features.csv has no feature `{feature}`")
        return self.root / self.features[feature]["chunk_path"].format(chunk_id=chunk)

    def member(self, feature: str, alias: str, clip_id: str) -> str:
        members = self.features[feature]["members"]
        if not members or alias not in members:
            raise Skip("feature_unknown", f"features.csv: `{feature}` has no zip member alias `{alias}`")
        return members[alias].format(clip_id=clip_id)


class ChunkFiles:
    """Open zips and parquet tables of one chunk, each opened once."""

    def __init__(self, mirror: Mirror, chunk: int):
        self.m = mirror
        self.chunk = chunk
        self.zips: dict[str, zipfile.ZipFile | Skip] = {}
        self.tables: dict[str, dict | Skip] = {}

    def close(self):
        for z in self.zips.values():
            if isinstance(z, zipfile.ZipFile):
                z.close()

    def _zip(self, feature: str) -> zipfile.ZipFile:
        if feature not in self.zips:
            path = self.m.feature_file(feature, self.chunk)
            if not path.is_file():
                self.zips[feature] = Skip("file_absent", f"{path} is listed but not in the mirror")
            else:
                try:
                    self.zips[feature] = zipfile.ZipFile(path)
                except (zipfile.BadZipFile, OSError) as e:
                    self.zips[feature] = Skip("corrupt_zip", f"{path}: {e}")
        z = self.zips[feature]
        if isinstance(z, Skip):
            raise z
        return z

    def read_member(self, feature: str, alias: str, clip_id: str) -> bytes:
        z = self._zip(feature)
        name = self.m.member(feature, alias, clip_id)
        try:
            return z.read(name)
        except KeyError:
            raise Skip("member_absent", f"{z.filename}: no member {name}")
        except (zipfile.BadZipFile, OSError, EOFError, ValueError) as e:
            raise Skip("corrupt_member", f"{z.filename}: member {name}: {e}")

    def read_member_parquet(self, feature: str, alias: str, clip_id: str, cols) -> dict:
        data = self.read_member(feature, alias, clip_id)
        name = self.m.member(feature, alias, clip_id)
        try:
            t = pq.read_table(io.BytesIO(data), columns=None)
        except Exception as e:
            raise Skip("corrupt_member", f"{self.m.feature_file(feature, self.chunk)}: member {name}: {e}")
        missing = [c for c in cols if c not in t.column_names]
        if missing:
            raise Skip("bad_schema", f"member {name}: missing column(s) {', '.join(missing)}")
        return {c: t.column(c).to_numpy() for c in cols}  # numpy columns: real tables are large

    def table_row(self, feature: str, clip_id: str, cols) -> dict:
        if feature not in self.tables:
            path = self.m.feature_file(feature, self.chunk)
            if not path.is_file():
                self.tables[feature] = Skip("file_absent", f"{path} is listed but not in the mirror")
            else:
                try:
                    t = pq.read_table(path).to_pydict()
                    ids = clip_ids_of(t, path)
                    self.tables[feature] = {"ids": {c: i for i, c in enumerate(ids)}, "t": t, "path": path}
                except (Exception, SystemExit) as e:
                    self.tables[feature] = Skip("corrupt_file", f"{path}: {e}")
        tab = self.tables[feature]
        if isinstance(tab, Skip):
            raise tab
        i = tab["ids"].get(clip_id)
        if i is None:
            raise Skip("member_absent", f"{tab['path']}: no row for clip {clip_id}")
        missing = [c for c in cols if c not in tab["t"]]
        if missing:
            raise Skip("bad_schema", f"{tab['path']}: missing column(s) {', '.join(missing)}")
        return {c: tab["t"][c][i] for c in cols}


# ----------------------------------------------------------------------------------------------
# Geometry


class Egomotion:
    """rig -> anchor poses, interpolated exactly as physical_ai_av.utils.interpolation does."""

    COLS = ("timestamp", "qx", "qy", "qz", "qw", "x", "y", "z", "vx", "vy", "vz", "ax", "ay", "az", "curvature")

    def __init__(self, t: dict, where: str):
        ts = np.asarray(t["timestamp"], dtype=np.int64)
        if len(ts) < 4:
            raise Skip("egomotion_window", f"{where}: only {len(ts)} samples")
        if np.any(np.diff(ts) <= 0):
            raise Skip("bad_data", f"{where}: timestamps not strictly increasing")
        q = np.stack([np.asarray(t[k], dtype=np.float64) for k in ("qx", "qy", "qz", "qw")], -1)
        xyz = np.stack([np.asarray(t[k], dtype=np.float64) for k in ("x", "y", "z")], -1)
        curv = np.asarray(t["curvature"], dtype=np.float64)
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(xyz)) and np.all(np.isfinite(curv))):
            raise Skip("bad_data", f"{where}: non-finite pose or curvature")
        if np.any(np.abs(np.linalg.norm(q, axis=1) - 1.0) > 1e-3):
            raise Skip("bad_data", f"{where}: quaternion not unit length")
        self.t_first, self.t_last = int(ts[0]), int(ts[-1])
        rel = ts - ts[0]
        self.slerp = Slerp(rel, Rotation.from_quat(q))  # scalar-last quaternions
        self.spline = CubicSpline(rel, xyz, extrapolate=False)
        self.d1 = self.spline.derivative(1)
        self.d2 = self.spline.derivative(2)
        curv_i = make_interp_spline(rel, curv, k=1)
        curv_i.extrapolate = False
        self.curv = curv_i

    def covers(self, t_us) -> bool:
        t = np.asarray(t_us)
        return bool(t.min() >= self.t_first and t.max() <= self.t_last)

    def _rel(self, t_us):
        return (np.asarray(t_us, dtype=np.int64) - self.t_first).astype(np.float64)

    def rot(self, t_us) -> Rotation:
        return self.slerp(self._rel(t_us))

    def trans(self, t_us) -> np.ndarray:
        return self.spline(self._rel(t_us))


def yaw_of(rot: Rotation) -> np.ndarray:
    m = rot.as_matrix()
    return np.arctan2(m[..., 1, 0], m[..., 0, 0])


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def box_corners(cx, cy, yaw, length, width) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    hl, hw = length / 2, width / 2
    return np.array([[cx + c * dx - s * dy, cy + s * dx + c * dy] for dx, dy in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))])


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test on two convex quadrilaterals (corners [4, 2])."""
    for poly in (a, b):
        for i in range(4):
            e = poly[(i + 1) % 4] - poly[i]
            axis = np.array([-e[1], e[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


# ----------------------------------------------------------------------------------------------
# One sample


def grid_times(t0: int) -> np.ndarray:
    return t0 + (np.arange(ls.STEPS, dtype=np.int64) - (ls.HIST - 1)) * DT_US


def ego_tracks(ego: Egomotion, t0: int, where: str):
    g = grid_times(t0)
    if not ego.covers(g):
        raise Skip(
            "egomotion_window",
            f"{where}: covers [{ego.t_first / US:.3f}, {ego.t_last / US:.3f}] s, the window needs "
            f"[{g[0] / US:.3f}, {g[-1] / US:.3f}] s (no extrapolation)",
        )
    r0 = ego.rot(t0)
    p0 = ego.trans(t0)
    r0inv = r0.inv()
    rot = ego.rot(g)
    xy = r0inv.apply(ego.trans(g) - p0)[:, :2]
    yaw = yaw_of(r0inv * rot)
    # Velocity / acceleration of the rig origin in the anchor frame, then in rig(t_i).
    vel = rot.inv().apply(ego.d1(ego._rel(g))) * US
    acc = rot.inv().apply(ego.d2(ego._rel(g))) * US * US
    speed = vel[:, 0]
    yaw_rate = ego.curv(ego._rel(g)) * speed
    hist = np.stack([xy[:16, 0], xy[:16, 1], yaw[:16], speed[:16], yaw_rate[:16], acc[:16, 0]], -1)
    fut = np.stack([xy[16:, 0], xy[16:, 1], yaw[16:]], -1)
    return hist.astype(np.float32), fut.astype(np.float32), r0, p0


def resample(tt: np.ndarray, vals: np.ndarray, g: np.ndarray, max_gap_us: int):
    """One track onto the grid `g`: linear interpolation of [x, y, yaw, length, width] between
    observations at times `tt` (sorted, unique), never outside [tt[0], tt[-1]] and never across a
    gap longer than `max_gap_us`. vx, vy = the slope of the interpolating segment (at an
    observation: the segment after it, else the one before; a lone observation has 0)."""
    n = len(tt)
    states = np.zeros((len(g), 7), np.float32)
    j = np.clip(np.searchsorted(tt, g, side="right") - 1, 0, n - 1)
    b = np.minimum(j + 1, n - 1)
    exact = tt[j] == g
    span = (tt[b] - tt[j]).astype(np.float64)
    valid = (g >= tt[0]) & (g <= tt[-1]) & (exact | (span <= max_gap_us))
    w = np.where(exact | (span == 0), 0.0, (g - tt[j]) / np.where(span == 0, 1, span))
    v = vals[j] + w[:, None] * (vals[b] - vals[j])
    ok_after = (j + 1 < n) & (span <= max_gap_us)
    ok_before = (j >= 1) & ((tt[j] - tt[np.maximum(j - 1, 0)]) <= max_gap_us)
    seg = np.where(ok_after, j, np.where(exact & ok_before, j - 1, -1))
    s0, s1 = np.maximum(seg, 0), np.minimum(np.maximum(seg, 0) + 1, n - 1)
    dt = np.where(seg >= 0, (tt[s1] - tt[s0]) / US, 1.0)
    vel = np.where((seg >= 0)[:, None], (vals[s1, :2] - vals[s0, :2]) / dt[:, None], 0.0)
    states[:, :5] = v
    states[:, 2] = wrap(v[:, 2])
    states[:, 5:] = vel
    states[~valid] = 0
    return states, valid


OBST_COLS = (
    "timestamp_us", "track_id", "label_class", "center_x", "center_y", "center_z", "size_x", "size_y",
    "orientation_x", "orientation_y", "orientation_z", "orientation_w", "reference_frame",
    "reference_frame_timestamp_us",
)


def agent_tracks(t: dict, ego: Egomotion, t0: int, r0, p0, ego_dims, max_agents, max_gap_us, stats, where):
    n = len(t["timestamp_us"])
    empty = (np.zeros((0, ls.STEPS, 7), np.float32), np.zeros((0,), np.uint8), np.zeros((0, ls.STEPS), bool))
    if n == 0:
        return empty
    frames = set(t["reference_frame"])
    if frames - {"rig"}:
        raise Skip("bad_data", f"{where}: reference_frame {sorted(frames - {'rig'})} (expected rig)")
    ts = np.asarray(t["timestamp_us"], dtype=np.int64)
    tref = np.asarray(t["reference_frame_timestamp_us"], dtype=np.int64)
    inside = (tref >= ego.t_first) & (tref <= ego.t_last)
    stats["obstacle_rows_outside_egomotion"] += int((~inside).sum())
    num = np.stack([np.asarray(t[k], dtype=np.float64) for k in (
        "center_x", "center_y", "center_z", "orientation_x", "orientation_y", "orientation_z", "orientation_w",
        "size_x", "size_y")], -1)
    good = np.all(np.isfinite(num), 1) & (num[:, 7] > 0) & (num[:, 8] > 0) & (np.linalg.norm(num[:, 3:7], axis=1) > 0.5)
    stats["obstacle_rows_bad_values"] += int((inside & ~good).sum())  # NaN / null / non-positive size
    idx = np.nonzero(inside & good)[0]
    if len(idx) == 0:
        return empty
    c, q, size = num[idx, 0:3], num[idx, 3:7], num[idx, 7:9]
    # rig(t_ref) -> anchor -> rig(t0).
    r_ref = ego.rot(tref[idx])
    r0inv = r0.inv()
    pos = r0inv.apply(r_ref.apply(c) + ego.trans(tref[idx]) - p0)[:, :2]
    yaw = yaw_of(r0inv * r_ref * Rotation.from_quat(q))
    tids = [str(t["track_id"][i]) for i in idx]
    labels = [str(t["label_class"][i]) for i in idx]
    tsi = ts[idx]
    g = grid_times(t0)
    ego_box = box_corners(ego_dims[2], 0.0, 0.0, ego_dims[0], ego_dims[1])
    raw_yaw = yaw_of(Rotation.from_quat(q))  # in each row's own rig(t_ref)
    tracks = {}
    for k, tid in enumerate(tids):
        tracks.setdefault(tid, []).append(k)
    out = []
    for tid in sorted(tracks):
        rows = np.array(tracks[tid])
        rows = rows[np.argsort(tsi[rows], kind="stable")]
        keep = np.concatenate([[True], np.diff(tsi[rows]) > 0])  # drop duplicate timestamps
        rows = rows[keep]
        label = labels[rows[0]]
        stats["class_counts"][label] = stats["class_counts"].get(label, 0) + 1
        vals = np.stack([pos[rows, 0], pos[rows, 1], np.unwrap(yaw[rows]), size[rows, 0], size[rows, 1]], -1)
        states, valid = resample(tsi[rows], vals, g, max_gap_us)
        if not valid.any():
            stats["tracks_outside_window"] += 1
            continue
        # Ego self-label: the box overlaps the ego footprint at t0 (or, for a track not seen at
        # t0, in the rig frame of its observation nearest t0).
        if valid[ls.HIST - 1]:
            box = states[ls.HIST - 1, :5]
        else:
            r = rows[np.argmin(np.abs(tsi[rows] - t0))]
            box = (c[r, 0], c[r, 1], raw_yaw[r], size[r, 0], size[r, 1])
        if boxes_overlap(ego_box, box_corners(*box)):
            stats["ego_self_label_tracks_dropped"] += 1
            continue
        if valid[ls.HIST - 1]:
            dist = math.hypot(states[ls.HIST - 1, 0], states[ls.HIST - 1, 1])
        else:
            dist = float(np.hypot(states[valid, 0], states[valid, 1]).min())
        out.append((dist, tid, CLASS_MAP.get(label, ls.OTHER), states, valid))
    out.sort(key=lambda e: (e[0], e[1]))
    if len(out) > max_agents:
        stats["tracks_beyond_max_agents"] += len(out) - max_agents
        out = out[:max_agents]
    if not out:
        return empty
    return (
        np.stack([o[3] for o in out]),
        np.array([o[2] for o in out], np.uint8),
        np.stack([o[4] for o in out]),
    )


def resize(frame, width: int, height: int, mode: str) -> np.ndarray:
    import av

    if mode == "crop":  # centre crop to the target aspect ratio first
        img = frame.to_ndarray(format="rgb24")
        h, w = img.shape[:2]
        if w * height > h * width:
            cw = max(1, round(h * width / height))
            img = img[:, (w - cw) // 2:(w - cw) // 2 + cw]
        else:
            ch = max(1, round(w * height / width))
            img = img[(h - ch) // 2:(h - ch) // 2 + ch]
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
    return frame.reformat(width=width, height=height, format="rgb24", interpolation="AREA").to_ndarray()


def decode_frames(video: bytes, indices: list[int], width: int, height: int, mode: str, where: str) -> np.ndarray:
    """Frames `indices` (0-based, presentation order) of a constant-frame-rate video, resized.

    Seeks to the key frame before the first wanted frame and numbers frames by pts, as
    physical_ai_av's SeekVideoReader does, so a 20 s clip is not decoded from its start.
    """
    import av

    want = set(indices)
    got = {}
    last = -1
    try:
        with av.open(io.BytesIO(video)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            start = stream.start_time or 0
            rate = stream.average_rate or stream.guessed_rate
            if not rate or not stream.time_base:
                raise Skip("corrupt_member", f"{where}: video has no frame rate / time base")
            pts_per_frame = 1 / (rate * stream.time_base)
            first = min(want)
            if first > 0:
                container.seek(int(start + pts_per_frame * first), backward=True, any_frame=False, stream=stream)
            for frame in container.decode(stream):
                if frame.pts is None:
                    raise Skip("corrupt_member", f"{where}: decoded frame without pts")
                i = int(round(float((frame.pts - start) / pts_per_frame)))
                last = max(last, i)
                if i in want and i not in got:
                    got[i] = resize(frame, width, height, mode)
                if len(got) == len(want) or i > max(want):
                    break
    except (av.error.FFmpegError, ValueError, IndexError, ZeroDivisionError) as e:
        raise Skip("corrupt_member", f"{where}: video does not decode: {e}")
    if len(got) < len(want):
        raise Skip("video_short", f"{where}: video ends at frame {last}, needs frame {max(want)}")
    return np.stack([got[i] for i in indices])


def camera_frames(files: ChunkFiles, clip_id: str, t0: int, cfg: dict, mode: str) -> np.ndarray:
    nf, w, h = cfg["camera.frames"], cfg["camera.width"], cfg["camera.height"]
    req = np.array([t0 - (nf - 1 - i) * DT_US for i in range(nf)], dtype=np.int64)
    out = []
    for cam in CAMERAS:
        where = f"clip {clip_id}: {cam}"
        ts_t = files.read_member_parquet(cam, "frame_timestamps", clip_id, ("timestamp",))
        ts = np.asarray(ts_t["timestamp"], dtype=np.int64)
        if len(ts) == 0 or np.any(np.diff(ts) <= 0):
            raise Skip("bad_data", f"{where}: frame timestamps empty or not strictly increasing")
        if req.min() < ts[0] or req.max() > ts[-1]:
            raise Skip(
                "video_short",
                f"{where}: frames span [{ts[0] / US:.3f}, {ts[-1] / US:.3f}] s, need [{req.min() / US:.3f}, {req.max() / US:.3f}] s",
            )
        idx = (np.searchsorted(ts, req, side="right") - 1).tolist()
        video = files.read_member(cam, "video", clip_id)
        out.append(decode_frames(video, idx, w, h, mode, where))
    return np.stack(out)


def load_map(drivable_dir: Path | None, clip_id: str, r0, p0):
    if drivable_dir is None:
        return None
    path = drivable_dir / f"{clip_id}.json"
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
        frame = doc["frame"]
        if frame not in ("anchor", "rig_t0"):
            raise ValueError(f"frame `{frame}` (expected anchor or rig_t0)")
        polys = []
        for pi, p in enumerate(doc["polygons"]):
            rings = []
            for ring in [p["exterior"], *p.get("holes", [])]:
                r = np.asarray(ring, dtype=np.float64)
                if r.ndim != 2 or r.shape[1] != 2 or r.shape[0] < 3 or not np.all(np.isfinite(r)):
                    raise ValueError(f"polygon {pi}: a ring needs >= 3 finite [x, y] vertices")
                if frame == "anchor":
                    pts = np.concatenate([r, np.full((len(r), 1), p0[2])], 1)
                    r = r0.inv().apply(pts - p0)[:, :2]
                rings.append(r.tolist())
            polys.append((rings[0], rings[1:]))
    except (ValueError, KeyError, TypeError, json.JSONDecodeError) as e:
        raise Skip("bad_map", f"{path}: {e}")
    return polys


def classify(hist, fut, agent_states, agent_class, agent_valid) -> str:
    """A deliberately simple scenario rule on the ego trajectory and the lead agent.

    Turning Maneuver: |yaw at t0+6.4| > 45 deg. Lane Change: lateral offset at t0+6.4 > 2.5 m with
    |yaw| < 15 deg there. Stop for Vehicle: the ego (> 2 m/s at t0) comes below 0.5 m/s within the
    horizon with a vehicle/truck ahead (0 < x < 30 m, |y| < 2 m at t0). Lead Vehicle Following:
    such a lead vehicle and ego speed > 2 m/s. Otherwise General Driving.
    """
    yaw_end, y_end = abs(float(fut[-1, 2])), abs(float(fut[-1, 1]))
    if yaw_end > math.radians(45):
        return "Turning Maneuver"
    if y_end > 2.5 and yaw_end < math.radians(15):
        return "Lane Change"
    t0 = ls.HIST - 1
    lead = False
    for st, c, v in zip(agent_states, agent_class, agent_valid):
        if v[t0] and c in (ls.VEHICLE, ls.TRUCK) and 0 < st[t0, 0] < 30 and abs(st[t0, 1]) < 2:
            lead = True
    speed0 = float(hist[-1, 3])
    fut_speed = np.linalg.norm(np.diff(np.concatenate([[[0.0, 0.0]], fut[:, :2]]), axis=0), axis=1) / 0.1
    if lead and speed0 > 2 and fut_speed.min() < 0.5:
        return "Stop for Vehicle"
    if lead and speed0 > 2:
        return "Lead Vehicle Following"
    return "General Driving"


def rationale_for(events, t0: int, mode_events: bool, window_us: int):
    """The CoC text of the event at t0 (event mode) or of the nearest event within the window."""
    if not events:
        return None, "absent"
    if mode_events:
        cands = [e for e in events if e[0] == t0]
    else:
        best = min(events, key=lambda e: (abs(e[0] - t0), e[0]))
        cands = [best] if abs(best[0] - t0) <= window_us else []
    if not cands:
        return None, "absent"
    text = cands[0][1]
    if text is None or not str(text).strip():
        return None, "empty"
    return str(text).strip(), "attached"


REQUIRED = ("egomotion", "obstacle.offline", "vehicle_dimensions")


def import_sample(m: Mirror, files: ChunkFiles, clip_id: str, t0: int, opts: dict, stats: dict):
    cfg = opts["cfg"]
    need = list(REQUIRED) + ([] if opts["no_cameras"] else CAMERAS)
    for feat in need:
        col = m.presence.get(feat)
        if col is not None and not bool(col.get(clip_id, False)):
            raise Skip("feature_absent", f"metadata/feature_presence.parquet: {feat} = false for clip {clip_id}")
    eg = files.read_member_parquet("egomotion", "egomotion", clip_id, Egomotion.COLS)
    ego = Egomotion(eg, f"clip {clip_id}: egomotion")
    hist, fut, r0, p0 = ego_tracks(ego, t0, f"clip {clip_id}: egomotion")
    vd = files.table_row("vehicle_dimensions", clip_id, ("length", "width", "rear_axle_to_bbox_center"))
    dims = np.array([vd["length"], vd["width"], vd["rear_axle_to_bbox_center"]], np.float64)
    if not np.all(np.isfinite(dims)) or dims[0] <= 0 or dims[1] <= 0:
        raise Skip("bad_data", f"clip {clip_id}: vehicle_dimensions {dims.tolist()} (need positive length/width)")
    ob = files.read_member_parquet("obstacle.offline", "obstacle.offline", clip_id, OBST_COLS)
    states, cls, valid = agent_tracks(
        ob, ego, t0, r0, p0, dims, cfg["data.max_agents"], opts["max_gap_us"], stats, f"clip {clip_id}: obstacle.offline"
    )
    cams = None if opts["no_cameras"] else camera_frames(files, clip_id, t0, cfg, opts["resize"])
    polys = load_map(opts["drivable"], clip_id, r0, p0)
    text, coc = rationale_for(m.events.get(clip_id), t0, opts["t0_events"], opts["coc_window_us"])
    scenario = classify(hist, fut, states, cls, valid) if opts["scenario"] == "heuristic" else "General Driving"
    sid = f"{clip_id}@{t0}" if opts["t0_events"] else clip_id
    clip = ls.Clip(
        id=sid, scenario=scenario, ego_hist=hist, ego_future=fut, agent_states=states, agent_class=cls,
        agent_valid=valid, ego_dims=dims.astype(np.float32), rationale=text, map=polys, camera=cams,
    )
    clip.validate()
    return clip, coc


def new_stats() -> dict:
    return {
        "obstacle_rows_outside_egomotion": 0,
        "obstacle_rows_bad_values": 0,
        "tracks_outside_window": 0,
        "ego_self_label_tracks_dropped": 0,
        "tracks_beyond_max_agents": 0,
        "class_counts": {},
    }


def run_chunk(task):
    """Worker: every sample of one chunk. Returns results in input order."""
    root, chunk, samples, opts = task
    m = _MIRROR if _MIRROR is not None else Mirror(root)
    files = ChunkFiles(m, chunk)
    results = []
    try:
        for clip_id, t0 in samples:
            stats = new_stats()
            try:
                clip, coc = import_sample(m, files, clip_id, t0, opts, stats)
                results.append(("ok", clip_id, t0, clip, coc, stats))
            except Skip as s:
                results.append(("skip", clip_id, t0, s.reason, s.detail, stats))
    finally:
        files.close()
    return results


_MIRROR = None


def _init_worker(root):
    global _MIRROR
    _MIRROR = Mirror(root)


def split_name(s: str) -> str:
    if not re.fullmatch(r"[A-Za-z0-9_\-]+", s):
        raise SystemExit(f"clip_index.parquet: split `{s}` is not usable as a directory name")
    return s


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mirror", type=Path, help="local PhysicalAI-AV mirror (holds features.csv)")
    ap.add_argument("--out", type=Path, required=True, help="output lcdrive dataset directory")
    ap.add_argument("--config", help="lcdrive TOML config (reads seed, camera.*, data.shard_size, data.max_agents)")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--seed", type=int, help="overrides `seed` (recorded in the manifest; the import is deterministic)")
    ap.add_argument("--clips", help="comma-separated clip ids (default: all in clip_index)")
    ap.add_argument("--chunks", help="comma-separated chunk numbers")
    ap.add_argument("--splits", help="comma-separated dataset splits to import (default: all)")
    ap.add_argument("--limit", type=int, help="at most this many clips (after the other filters)")
    ap.add_argument("--t0", default="5.1", help="seconds from clip start, or `events` (one sample per reasoning event)")
    ap.add_argument("--resize", choices=("crop", "stretch"), default="crop", help="centre-crop to the aspect ratio, or stretch")
    ap.add_argument("--no-cameras", action="store_true", help="store no camera frames")
    ap.add_argument("--drivable", type=Path, help="directory of <clip_id>.json drivable-area polygons")
    ap.add_argument("--scenario", choices=("heuristic", "general"), default="heuristic")
    ap.add_argument("--max-gap-s", type=float, default=0.5, help="longest obstacle gap interpolated over")
    ap.add_argument("--coc-window-s", type=float, default=2.0, help="fixed t0: attach the nearest CoC event this close")
    ap.add_argument("--workers", type=int, default=1)
    a = ap.parse_args(argv)
    sets = list(a.sets) + ([f"seed={a.seed}"] if a.seed is not None else [])
    cfg = load_config(a.config, sets)
    started = time.perf_counter()
    m = Mirror(a.mirror)

    ids = list(m.clips)
    if a.clips:
        want = [c.strip() for c in a.clips.split(",") if c.strip()]
        unknown = [c for c in want if c not in m.chunk]
        if unknown:
            raise SystemExit(f"{a.mirror / 'clip_index.parquet'}: unknown clip id(s) {', '.join(unknown)}")
        ids = want
    if a.chunks:
        chunks = {int(c) for c in a.chunks.split(",")}
        ids = [c for c in ids if m.chunk[c] in chunks]
    if a.splits:
        splits = {s.strip() for s in a.splits.split(",")}
        ids = [c for c in ids if m.split[c] in splits]
    if a.limit is not None:
        ids = ids[: a.limit]
    t0_events = a.t0 == "events"
    skipped = []
    samples = []
    for c in ids:
        if t0_events:
            evs = m.events.get(c, [])
            if not evs:
                skipped.append({"clip_id": c, "t0_us": None, "reason": "no_events", "detail": "reasoning/ood_reasoning.parquet has no event for this clip"})
            samples.extend((c, e[0]) for e in evs)
        else:
            try:
                samples.append((c, int(round(float(a.t0) * US))))
            except ValueError:
                raise SystemExit(f"--t0 `{a.t0}`: expected seconds or `events`")
    opts = {
        "cfg": cfg, "no_cameras": a.no_cameras, "resize": a.resize, "drivable": a.drivable,
        "scenario": a.scenario, "max_gap_us": int(a.max_gap_s * US), "coc_window_us": int(a.coc_window_s * US),
        "t0_events": t0_events,
    }
    by_chunk: dict[int, list] = {}
    for s in samples:
        by_chunk.setdefault(m.chunk[s[0]], []).append(s)
    # Work items: up to 16 samples of one chunk (each opens that chunk's files once).
    tasks = [(a.mirror, k, by_chunk[k][i:i + 16], opts) for k in sorted(by_chunk) for i in range(0, len(by_chunk[k]), 16)]
    if a.workers > 1 and len(tasks) > 1:
        with mp.get_context("spawn").Pool(a.workers, initializer=_init_worker, initargs=(a.mirror,)) as pool:
            parts = pool.map(run_chunk, tasks, chunksize=1)
    else:
        global _MIRROR
        _MIRROR = m
        parts = [run_chunk(t) for t in tasks]
    order = {s: i for i, s in enumerate(samples)}
    results = sorted((r for p in parts for r in p), key=lambda r: order[(r[1], r[2])])

    generator_config = {
        "source": "PhysicalAI-AV",
        "t0": a.t0,
        "resize": a.resize,
        "cameras": not a.no_cameras,
        "camera_width": cfg["camera.width"],
        "camera_height": cfg["camera.height"],
        "camera_frames": cfg["camera.frames"],
        "max_agents": cfg["data.max_agents"],
        "max_gap_s": a.max_gap_s,
        "coc_window_s": a.coc_window_s,
        "scenario_rule": a.scenario,
        "drivable_area": a.drivable is not None,
        "interpolation": "egomotion: SLERP rotation, cubic-spline translation, no extrapolation (physical_ai_av 0.2.3)",
    }
    writer = ls.DatasetWriter(a.out, GENERATOR, cfg["seed"], generator_config, [] if a.no_cameras else CAMERAS, cfg["data.shard_size"])
    totals = new_stats()
    coc = {"attached": 0, "empty": 0, "absent": 0}
    n_ok = n_map = 0
    for r in results:
        kind, cid, t0, *rest = r
        if kind == "ok":  # track statistics of imported clips only
            for k, v in rest[-1].items():
                if k == "class_counts":
                    for lab, n in v.items():
                        totals[k][lab] = totals[k].get(lab, 0) + n
                else:
                    totals[k] += v
            clip, c = rest[0], rest[1]
            writer.add(split_name(m.split[cid]), clip)
            coc[c] += 1
            n_ok += 1
            n_map += clip.map is not None
        else:
            skipped.append({"clip_id": cid, "t0_us": t0, "reason": rest[0], "detail": rest[1]})
    manifest = writer.finish() if n_ok else None
    elapsed = time.perf_counter() - started
    counts: dict[str, int] = {}
    for s in skipped:
        counts[s["reason"]] = counts.get(s["reason"], 0) + 1
    report = {
        "mirror": str(a.mirror),
        "samples_requested": len(samples),
        "imported": n_ok,
        "skipped": len(skipped),
        "skip_counts": dict(sorted(counts.items())),
        "skipped_clips": skipped,
        "coc_text": coc,
        "drivable_area": {"with_map": n_map, "without_map_offroad_not_computable": n_ok - n_map},
        "agents": {k: (dict(sorted(v.items())) if isinstance(v, dict) else v) for k, v in totals.items()},
        "splits": {s: i["clips"] for s, i in (manifest or {"splits": {}})["splits"].items()},
        "elapsed_s": round(elapsed, 3),
        "clips_per_min": round(60 * n_ok / elapsed, 1) if elapsed > 0 else None,
        "workers": a.workers,
    }
    a.out.mkdir(parents=True, exist_ok=True)
    ls.atomic_write(a.out / "import_report.json", json.dumps(report, indent=2).encode())
    print(f"imported {n_ok} of {len(samples)} samples into {a.out} in {elapsed:.1f} s ({report['clips_per_min']} clips/min)")
    for s, n in report["splits"].items():
        print(f"  split {s}: {n} clips")
    print(f"  CoC text: {coc['attached']} attached, {coc['empty']} empty, {coc['absent']} absent")
    if n_ok - n_map:
        print(f"  drivable area: {n_map} with map; {n_ok - n_map} without (OffRoad not computable)")
    print(f"  ego self-label tracks dropped: {totals['ego_self_label_tracks_dropped']}")
    print(f"skipped {len(skipped)}: " + (", ".join(f"{k} {v}" for k, v in sorted(counts.items())) or "none"))
    for s in skipped:
        t = "" if s["t0_us"] is None else f" t0={s['t0_us'] / US:.2f}s"
        print(f"  skip {s['clip_id']}{t}: {s['reason']}: {s['detail']}")
    print(f"report: {a.out / 'import_report.json'}")
    if n_ok == 0:
        print("error: no clip could be imported (see the skip list above)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
