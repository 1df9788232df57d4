#!/usr/bin/env python3
"""Write a tiny PhysicalAI-AV mirror, in the published layout, with known analytic motion.

    python3 scripts/make_pai_fixture.py OUT_DIR [COPIES]

COPIES > 1 adds renamed copies of the good clips (throughput measurements).

Layout (as in the release; see shared/docs/REFERENCE.md §1 and physical_ai_av 0.2.3's dataset.py):
  features.csv                       feature, directory, chunk_path, clip_files_in_zip (JSON)
  clip_index.parquet                 clip_id, chunk, split
  metadata/feature_presence.parquet  clip_id, one bool column per feature
  metadata/data_collection.parquet   clip_id, country, month, hour_of_day, platform_class
  camera/<cam>/<cam>.chunk_0000.zip  <clip>.<cam>.mp4 (H.264, 30 fps), <clip>.<cam>.timestamps.parquet,
                                     <clip>.<cam>.blurred_boxes.parquet   (zip members stored)
  calibration/{camera_intrinsics,sensor_extrinsics,vehicle_dimensions}/<kind>.chunk_0000.parquet
  labels/egomotion/egomotion.chunk_0000.zip              <clip>.egomotion.parquet (100 Hz)
  labels/obstacle.offline/obstacle.offline.chunk_0000.zip <clip>.obstacle.offline.parquet (10 Hz)
  reasoning/ood_reasoning.parquet    clip_id, events: list<struct{event_start_timestamp, event_cluster, coc}>

Good clips (motion in closed form so a test can hand-compute every pose, see `ego_pose`,
`agent_pose`): `circle` drives a circle (10 m/s, 0.1 rad/s); `straight` accelerates along x
(5 m/s + 0.5 m/s^2) behind a lead car and has a drivable-area polygon; `plain` is `straight`
without reasoning row. Obstacle rows are written in rig(t_row), off the 10 Hz grid (t = 0.033 +
0.1 k s). Video frame i shows its index as 8 black/white bits (top half) and the camera
(bottom half: black = wide, white = tele), with a red strip at the left edge that a centre crop
removes. One broken clip per real-world mess: `bad_presence` (feature_presence says the tele
camera is absent), `bad_egowindow` (egomotion ends at 9 s), `bad_video_ts` (frame timestamps end
at 3 s), `bad_video_mp4` (timestamps claim 6 s, the MP4 holds 2 s), `bad_zip` (its egomotion
member's bytes are corrupted: CRC error), `bad_partial` (chunk 1: listed, files not mirrored).
"""

from __future__ import annotations

import functools
import io
import json
import math
import sys
import zipfile
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from scipy.spatial.transform import Rotation

US = 1_000_000
CAMERAS = ["camera_front_wide_120fov", "camera_front_tele_30fov"]
VIDEO_W, VIDEO_H, FPS = 160, 64, 30
# Frame i's end timestamp = VIDEO_T0[cam] + round((i + 1) * 1e6 / 30)  (negative values occur).
VIDEO_T0 = {"camera_front_wide_120fov": -20_000, "camera_front_tele_30fov": 5_000}
STRIP_W = 20  # red strip, columns [0, 20)
BITS_X0, BIT_W = 40, 10  # bit k occupies columns [40 + 10 k, 50 + 10 k)
VEHICLE_DIMS = {"length": 4.9, "width": 2.1, "height": 1.5, "rear_axle_to_bbox_center": 1.35, "wheelbase": 2.9, "track_width": 1.6}

FEATURES = [
    ("camera_front_wide_120fov", "camera"),
    ("camera_front_tele_30fov", "camera"),
    ("camera_intrinsics", "calibration"),
    ("sensor_extrinsics", "calibration"),
    ("vehicle_dimensions", "calibration"),
    ("egomotion", "labels"),
    ("obstacle.offline", "labels"),
]

# clip id -> (chunk, split, motion, egomotion end s, video seconds, timestamps seconds)
CLIPS = {
    "circle": (0, "train", "circle", 20.0, 6.0, 6.0),
    "straight": (0, "val", "straight", 20.0, 6.0, 6.0),
    "plain": (0, "val", "straight", 20.0, 6.0, 6.0),
    "bad_presence": (0, "train", "straight", 20.0, 6.0, 6.0),
    "bad_egowindow": (0, "train", "straight", 9.0, 6.0, 6.0),
    "bad_video_ts": (0, "val", "straight", 20.0, 3.0, 3.0),
    "bad_video_mp4": (0, "val", "straight", 20.0, 2.0, 6.0),
    "bad_zip": (0, "train", "straight", 20.0, 6.0, 6.0),
    "bad_partial": (1, "train", "straight", 20.0, 6.0, 6.0),
}

EVENTS = {
    "circle": [(5_100_000, "WORK_ZONES", "Keep to the curve; the cone on the right is clear."), (9_000_000, "OTHER", "Second event on the curve.")],
    "straight": [(5_000_000, "OTHER", "")],  # an empty text: counted, not attached
}


def ego_pose(motion: str, t: float):
    """Analytic rig pose in the anchor frame (rig at t=0, yaw zeroed): x, y, yaw, v_long, a_long, curvature."""
    if motion == "circle":
        v, w = 10.0, 0.1
        r = v / w
        return r * math.sin(w * t), r * (1 - math.cos(w * t)), w * t, v, 0.0, w / v
    v0, a = 5.0, 0.5
    return v0 * t + 0.5 * a * t * t, 0.0, 0.0, v0 + a * t, a, 0.0


# Agents in the anchor frame: track id -> (class, motion fn t -> (x, y, yaw), size (l, w), observed [t_lo, t_hi] list)
def agents_for(motion: str):
    if motion == "circle":
        return {
            "1": ("automobile", lambda t: (40 + 8 * t, 30.0, 0.0), (4.5, 1.9), [(0.0, 20.0)]),
            "2": ("person", lambda t: (55.0, 10 + 1.2 * t, math.pi / 2), (0.6, 0.6), [(4.0, 6.0)]),
            "3": ("rider", lambda t: (30 + 4 * t, 6.0, 0.0), (1.8, 0.7), [(3.0, 5.0), (6.0, 9.0)]),
            "4": ("automobile", None, (4.8, 2.0), [(0.0, 20.0)]),  # the ego itself (self-label)
            "5": ("protruding_object", lambda t: (60.0, 20.0, 0.0), (0.5, 0.5), [(0.0, 20.0)]),
            "6": ("mystery_class", lambda t: (20.0 - 2 * t, -15.0, math.pi), (2.0, 1.0), [(0.0, 20.0)]),
            "7": ("heavy_truck", lambda t: (120.0 + 3 * t, 80.0, 3.0), (12.0, 2.6), [(0.0, 20.0)]),
        }
    return {
        "1": ("automobile", lambda t: (15 + 9 * t, 0.2, 0.0), (4.6, 1.9), [(0.0, 20.0)]),
        "2": ("bus", lambda t: (80 - 10 * t, 3.6, math.pi), (12.0, 2.5), [(0.0, 20.0)]),
        "4": ("automobile", None, (4.8, 2.0), [(0.0, 20.0)]),
        "8": ("automobile", None, (4.8, 2.0), [(0.0, 4.5), (6.0, 20.0)]),  # a self-label unseen at t0
    }


SELF_LABEL_RIG = (1.4, 0.1, 0.02)  # the self-label box centre (x, y, yaw) in rig(t_row)


def obstacle_times(spans):
    t = np.round(0.033 + 0.1 * np.arange(200), 3)
    keep = np.zeros(len(t), bool)
    for lo, hi in spans:
        keep |= (t >= lo - 1e-9) & (t <= hi + 1e-9)
    return t[keep]


def egomotion_table(motion: str, t_end: float) -> pa.Table:
    ts = np.arange(-50, int(round(t_end * 100)) + 1) * 10_000  # 100 Hz from -0.5 s
    cols = {k: [] for k in ("timestamp", "qx", "qy", "qz", "qw", "x", "y", "z", "vx", "vy", "vz", "ax", "ay", "az", "curvature")}
    for tu in ts:
        x, y, yaw, v, a, k = ego_pose(motion, tu / US)
        q = Rotation.from_euler("z", yaw).as_quat()  # scalar-last
        c, s = math.cos(yaw), math.sin(yaw)
        # Velocity and acceleration in the anchor frame (tangential + centripetal).
        acc_n = v * v * k
        row = [int(tu), *q, x, y, 0.0, v * c, v * s, 0.0, a * c - acc_n * s, a * s + acc_n * c, 0.0, k]
        for key, val in zip(cols, row):
            cols[key].append(val)
    return pa.table({k: pa.array(v, pa.int64() if k == "timestamp" else pa.float64()) for k, v in cols.items()})


def obstacle_table(motion: str) -> pa.Table:
    rows = []
    for tid, (cls, fn, (ln, wd), spans) in agents_for(motion).items():
        for t in obstacle_times(spans):
            ex, ey, eyaw, *_ = ego_pose(motion, t)
            if fn is None:
                rx, ry, ryaw = SELF_LABEL_RIG
            else:
                ax_, ay_, ayaw = fn(t)
                c, s = math.cos(eyaw), math.sin(eyaw)
                dx, dy = ax_ - ex, ay_ - ey
                rx, ry, ryaw = c * dx + s * dy, -s * dx + c * dy, ayaw - eyaw
            q = Rotation.from_euler("z", ryaw).as_quat()
            tu = int(round(t * US))
            rows.append((tu, tid, cls, rx, ry, 0.8, ln, wd, 1.5, *q, "rig", tu, "autolabel"))
    if motion == "circle":  # rows a reader must drop (and count): NaN centre, zero size, beyond egomotion
        nan_row = list(rows[0])
        nan_row[0] = nan_row[14] = 7_050_000
        nan_row[3] = float("nan")
        zero_row = list(rows[1])
        zero_row[0] = zero_row[14] = 7_060_000
        zero_row[6] = 0.0
        late_row = list(rows[2])
        late_row[0] = late_row[14] = 25_000_000
        rows += [tuple(nan_row), tuple(zero_row), tuple(late_row)]
    names = ["timestamp_us", "track_id", "label_class", "center_x", "center_y", "center_z", "size_x", "size_y", "size_z",
             "orientation_x", "orientation_y", "orientation_z", "orientation_w", "reference_frame",
             "reference_frame_timestamp_us", "source"]
    cols = list(zip(*rows))
    types = [pa.int64(), pa.string(), pa.string()] + [pa.float64()] * 10 + [pa.string(), pa.int64(), pa.string()]
    return pa.table({n: pa.array(list(c), t) for n, c, t in zip(names, cols, types)})


@functools.lru_cache(maxsize=None)
def label_bytes(kind: str, motion: str, t_end: float) -> bytes:
    return parquet_bytes(egomotion_table(motion, t_end) if kind == "ego" else obstacle_table(motion))


def parquet_bytes(t: pa.Table) -> bytes:
    buf = io.BytesIO()
    pq.write_table(t, buf)
    return buf.getvalue()


def frame_image(i: int, cam: str) -> np.ndarray:
    img = np.full((VIDEO_H, VIDEO_W, 3), 128, np.uint8)
    img[:, :STRIP_W] = (255, 0, 0)
    for k in range(8):
        x0 = BITS_X0 + BIT_W * k
        img[: VIDEO_H // 2, x0:x0 + BIT_W] = 255 if (i >> k) & 1 else 0
    img[VIDEO_H // 2:, BITS_X0:BITS_X0 + 8 * BIT_W] = 255 if cam == CAMERAS[1] else 0
    return img


@functools.lru_cache(maxsize=None)  # copies share their videos
def mp4_bytes(n_frames: int, cam: str) -> bytes:
    buf = io.BytesIO()
    with av.open(buf, "w", format="mp4") as out:
        s = out.add_stream("libx264", rate=FPS)
        s.width, s.height, s.pix_fmt = VIDEO_W, VIDEO_H, "yuv420p"
        s.options = {"crf": "12", "preset": "veryfast", "g": "30"}  # with B-frames
        for i in range(n_frames):
            for p in s.encode(av.VideoFrame.from_ndarray(frame_image(i, cam), format="rgb24")):
                out.mux(p)
        for p in s.encode():
            out.mux(p)
    return buf.getvalue()


def frame_timestamps(cam: str, seconds: float) -> np.ndarray:
    n = int(round(seconds * FPS))
    return np.array([VIDEO_T0[cam] + round((i + 1) * US / FPS) for i in range(n)], np.int64)


def write_zip(path: Path, members: dict[str, bytes]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as z:
        for name in sorted(members):
            z.writestr(name, members[name])


def corrupt_member(path: Path, name: str) -> None:
    """Flip bytes inside a stored member's data so reading it fails its CRC check."""
    with zipfile.ZipFile(path) as z:
        info = z.getinfo(name)
    data = bytearray(path.read_bytes())
    off = info.header_offset
    n_name = int.from_bytes(data[off + 26:off + 28], "little")
    n_extra = int.from_bytes(data[off + 28:off + 30], "little")
    start = off + 30 + n_name + n_extra
    mid = start + info.file_size // 2
    for k in range(16):
        data[mid + k] ^= 0x5A
    path.write_bytes(bytes(data))


def chunk_path(feature: str, directory: str) -> str:
    ext = "zip" if directory in ("camera", "labels") else "parquet"
    return f"{directory}/{feature}/{feature}.chunk_{{chunk_id:04d}}.{ext}"


def members_template(feature: str, directory: str):
    if directory == "camera":
        return {"video": f"{{clip_id}}.{feature}.mp4", "frame_timestamps": f"{{clip_id}}.{feature}.timestamps.parquet",
                "blurred_boxes": f"{{clip_id}}.{feature}.blurred_boxes.parquet"}
    if directory == "labels":
        return {feature: f"{{clip_id}}.{feature}.parquet"}
    return None


def write_reasoning(root: Path, key: str = "coc") -> None:
    """reasoning/ood_reasoning.parquet with the text under `key` (`coc` in the release, `cot` in recipes)."""
    ids, events = [], []
    for cid, evs in EVENTS.items():
        ids.append(cid)
        events.append([{"event_start_timestamp": t, "event_cluster": c, key: text} for t, c, text in evs])
    ev_type = pa.list_(pa.struct([("event_start_timestamp", pa.int64()), ("event_cluster", pa.string()), (key, pa.string())]))
    (root / "reasoning").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table({"clip_id": pa.array(ids), "events": pa.array(events, ev_type)}), root / "reasoning" / "ood_reasoning.parquet")


def drivable_area_anchor():
    """The drivable area of `straight` in the anchor frame: a road with a small hole (an island)."""
    return {"frame": "anchor", "polygons": [{"exterior": [[-50, -6], [300, -6], [300, 6], [-50, 6]],
                                             "holes": [[[100, -1], [102, -1], [102, 1], [100, 1]]]}]}


def replicate(copies: int) -> None:
    """Add `copies - 1` renamed copies of each good clip (for throughput measurements)."""
    for k in range(1, copies):
        for cid in ("circle", "straight", "plain"):
            CLIPS[f"{cid}_{k:03d}"] = CLIPS[cid]
            if cid in EVENTS:
                EVENTS[f"{cid}_{k:03d}"] = EVENTS[cid]
            if cid == "straight":
                DRIVABLE.append(f"{cid}_{k:03d}")


DRIVABLE = ["straight"]


def make_fixture(root: Path, copies: int = 1) -> None:
    replicate(copies)
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    with open(root / "features.csv", "w") as f:
        f.write("feature,directory,chunk_path,clip_files_in_zip\n")
        for feat, d in FEATURES:
            m = members_template(feat, d)
            js = "" if m is None else '"' + json.dumps(m).replace('"', '""') + '"'
            f.write(f"{feat},{d},{chunk_path(feat, d)},{js}\n")
    ids = list(CLIPS)
    pq.write_table(pa.table({"clip_id": ids, "chunk": pa.array([CLIPS[c][0] for c in ids], pa.int64()),
                             "split": [CLIPS[c][1] for c in ids]}), root / "clip_index.parquet")
    (root / "metadata").mkdir(exist_ok=True)
    presence = {"clip_id": ids}
    for feat, _ in FEATURES:
        presence[feat] = [not (c == "bad_presence" and feat == "camera_front_tele_30fov") for c in ids]
    pq.write_table(pa.table(presence), root / "metadata" / "feature_presence.parquet")
    pq.write_table(pa.table({"clip_id": ids, "country": ["United States"] * len(ids), "month": [6] * len(ids),
                             "hour_of_day": [14] * len(ids), "platform_class": ["hyperion_8"] * len(ids)}),
                   root / "metadata" / "data_collection.parquet")
    write_reasoning(root, "coc")
    on_disk = [c for c in ids if CLIPS[c][0] == 0]  # chunk 1 is listed but not mirrored

    ego_m, obs_m = {}, {}
    for c in on_disk:
        _, _, motion, t_end, _, _ = CLIPS[c]
        ego_m[f"{c}.egomotion.parquet"] = label_bytes("ego", motion, t_end)
        obs_m[f"{c}.obstacle.offline.parquet"] = label_bytes("obs", motion, t_end)
    write_zip(root / chunk_path("egomotion", "labels").format(chunk_id=0), ego_m)
    write_zip(root / chunk_path("obstacle.offline", "labels").format(chunk_id=0), obs_m)
    corrupt_member(root / chunk_path("egomotion", "labels").format(chunk_id=0), "bad_zip.egomotion.parquet")

    boxes = parquet_bytes(pa.table({"timestamp": pa.array([], pa.int64()), "x0": pa.array([], pa.float64())}))
    for cam in CAMERAS:
        mem = {}
        for c in on_disk:
            if c == "bad_presence" and cam == CAMERAS[1]:
                continue
            _, _, _, _, vid_s, ts_s = CLIPS[c]
            mem[f"{c}.{cam}.mp4"] = mp4_bytes(int(round(vid_s * FPS)), cam)
            mem[f"{c}.{cam}.timestamps.parquet"] = parquet_bytes(pa.table({"timestamp": frame_timestamps(cam, ts_s)}))
            mem[f"{c}.{cam}.blurred_boxes.parquet"] = boxes
        write_zip(root / chunk_path(cam, "camera").format(chunk_id=0), mem)

    calib = root / "calibration"
    intr = {k: [] for k in ["clip_id", "camera_name", "width", "height", "cx", "cy"] + [f"fw_poly_{i}" for i in range(5)] + [f"bw_poly_{i}" for i in range(5)]}
    extr = {k: [] for k in ("clip_id", "sensor_name", "qx", "qy", "qz", "qw", "x", "y", "z")}
    for c in on_disk:
        for cam, fov in zip(CAMERAS, (120.0, 30.0)):
            f_px = (VIDEO_W / 2) / math.radians(fov / 2)  # f-theta: r = f * theta
            for k, v in zip(intr, [c, cam, VIDEO_W, VIDEO_H, VIDEO_W / 2 - 0.5, VIDEO_H / 2 - 0.5, 0.0, f_px, 0.0, 0.0, 0.0, 0.0, 1 / f_px, 0.0, 0.0, 0.0]):
                intr[k].append(v)
            q = Rotation.from_euler("xyz", [-90, 0, -90], degrees=True).as_quat()  # camera z forward
            for k, v in zip(extr, [c, cam, *q, 1.8, 0.0, 1.5]):
                extr[k].append(v)
    for kind, table in (("camera_intrinsics", intr), ("sensor_extrinsics", extr),
                        ("vehicle_dimensions", {"clip_id": on_disk, **{k: [v] * len(on_disk) for k, v in VEHICLE_DIMS.items()}})):
        (calib / kind).mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(table), calib / kind / f"{kind}.chunk_0000.parquet")

    drv = root / "drivable"
    drv.mkdir(exist_ok=True)
    for cid in DRIVABLE:
        (drv / f"{cid}.json").write_text(json.dumps(drivable_area_anchor()))


if __name__ == "__main__":
    if len(sys.argv) not in (2, 3):
        sys.exit(__doc__)
    make_fixture(Path(sys.argv[1]), int(sys.argv[2]) if len(sys.argv) == 3 else 1)
    print(f"fixture mirror written to {sys.argv[1]}")
