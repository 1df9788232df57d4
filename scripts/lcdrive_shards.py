"""Write lcdrive datasets (manifest.json + <split>/shard_NNNNN.safetensors) from Python.

Mirrors `src/data/shard.rs` (format_version 1) exactly; `lcdrive data inspect --data DIR` is the
authority that validates what this writes. Per clip `cNNNNN` a shard holds
  ego_hist [16,6] f32, ego_future [64,3] f32, agent_states [N,80,7] f32, agent_class [N] u8,
  agent_valid [N,80] u8, ego_dims [3] f32, optional map_vertices [V,2] f32 / map_ring_len [R] i32 /
  map_poly_rings [P] i32, optional camera [cams,frames,H,W,3] u8, optional agent_dependence []
  f32 / agent_dependence_key [] f32 (metres; unknown for data without a simulator),
and the metadata entry `lcdrive` = JSON {format_version, split, clips:[{id, scenario, rationale,
agents, has_map, has_camera, has_agent_dependence, has_agent_dependence_key}]}. The manifest
records, as `camera`, the {cameras, frames, height, width} of the clips' frames and, per split
where some clip's agent dependence is known, its distribution (`agent_dependence`, as
`src/data/dependence.rs` computes it).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
from pathlib import Path

import numpy as np
from safetensors.numpy import save as st_save

FORMAT_VERSION = 1
HIST, FUT = 16, 64
STEPS = HIST + FUT
AGENT_FEATS = 7

# `data::Scenario` names (src/data/clip.rs), the paper's Table 2 row order.
SCENARIOS = [
    "General Driving",
    "Stop for Vehicle",
    "Speed Control",
    "Nudge Static Obstacle Maneuver",
    "Traffic Control Compliance",
    "Vulnerable Road Users (VRU)",
    "Lead Vehicle Following",
    "Intersection Navigation",
    "Lane Keeping",
    "Nudge Maneuver",
    "Lane Keeping Curve",
    "Merging",
    "Turning Maneuver",
    "Cut-In",
    "Lane Change",
]

# `data::AgentClass` discriminants.
VEHICLE, TRUCK, PEDESTRIAN, CYCLIST, STATIC, OTHER = range(6)


@dataclasses.dataclass
class Clip:
    id: str
    scenario: str
    ego_hist: np.ndarray  # [16, 6] x, y, yaw, speed, yaw_rate, accel
    ego_future: np.ndarray  # [64, 3] x, y, yaw
    agent_states: np.ndarray  # [N, 80, 7] x, y, yaw, length, width, vx, vy
    agent_class: np.ndarray  # [N] u8
    agent_valid: np.ndarray  # [N, 80] bool
    ego_dims: np.ndarray  # [3] length, width, rear_axle_to_center
    rationale: str | None = None
    # List of (exterior [[x, y], ...], [hole, ...]) in rig(t0), or None (OffRoad not computable).
    map: list | None = None
    camera: np.ndarray | None = None  # [cams, frames, H, W, 3] u8
    # Expert ADE (m) with every other agent / only the decisive one hidden; None: unknown.
    agent_dependence: float | None = None
    agent_dependence_key: float | None = None

    def validate(self) -> None:
        """The invariants `Clip::validate` checks; raises ValueError naming clip and field."""

        def fail(field, msg):
            raise ValueError(f"clip {self.id}: {field}: {msg}")

        def shape(field, a, want, dtype):
            if a.dtype != dtype:
                fail(field, f"dtype {a.dtype}, expected {dtype}")
            if tuple(a.shape) != tuple(want):
                fail(field, f"shape {a.shape}, expected {want}")
            if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
                fail(field, "non-finite value")

        if not self.id:
            fail("id", "empty")
        if self.scenario not in SCENARIOS:
            fail("scenario", f"unknown `{self.scenario}`")
        n = self.agent_states.shape[0]
        shape("ego_hist", self.ego_hist, (HIST, 6), np.float32)
        shape("ego_future", self.ego_future, (FUT, 3), np.float32)
        shape("agent_states", self.agent_states, (n, STEPS, AGENT_FEATS), np.float32)
        shape("agent_class", self.agent_class, (n,), np.uint8)
        shape("agent_valid", self.agent_valid, (n, STEPS), np.bool_)
        shape("ego_dims", self.ego_dims, (3,), np.float32)
        if np.any(self.agent_class > OTHER):
            fail("agent_class", "value > 5")
        v = self.agent_valid
        if np.any(v & ((self.agent_states[..., 3] <= 0) | (self.agent_states[..., 4] <= 0))):
            fail("agent_states", "non-positive size at a valid step")
        if self.ego_dims[0] <= 0 or self.ego_dims[1] <= 0:
            fail("ego_dims", "non-positive size")
        if self.map is not None:
            for pi, (ext, holes) in enumerate(self.map):
                for ri, ring in enumerate([ext, *holes]):
                    r = np.asarray(ring, dtype=np.float64)
                    if r.ndim != 2 or r.shape[0] < 3 or r.shape[1] != 2:
                        fail("map", f"polygon {pi} ring {ri} needs >= 3 [x, y] vertices")
                    if not np.all(np.isfinite(r)):
                        fail("map", f"polygon {pi} ring {ri} has a non-finite vertex")
        for field in ("agent_dependence", "agent_dependence_key"):
            v = getattr(self, field)
            if v is not None and not (np.isfinite(np.float32(v)) and np.float32(v) >= 0):
                fail(field, f"{v} (expected a finite distance >= 0 m)")
        if self.camera is not None:
            c = self.camera
            if c.dtype != np.uint8 or c.ndim != 5 or c.shape[4] != 3:
                fail("camera", f"expected u8 [cams, frames, H, W, 3], got {c.dtype} {c.shape}")


def encode_shard(split: str, clips: list[Clip]) -> bytes:
    tensors: dict[str, np.ndarray] = {}
    metas = []
    for j, c in enumerate(clips):
        c.validate()
        k = f"c{j:05d}"
        tensors[f"{k}.ego_hist"] = np.ascontiguousarray(c.ego_hist, dtype=np.float32)
        tensors[f"{k}.ego_future"] = np.ascontiguousarray(c.ego_future, dtype=np.float32)
        tensors[f"{k}.agent_states"] = np.ascontiguousarray(c.agent_states, dtype=np.float32)
        tensors[f"{k}.agent_class"] = np.ascontiguousarray(c.agent_class, dtype=np.uint8)
        tensors[f"{k}.agent_valid"] = np.ascontiguousarray(c.agent_valid, dtype=np.uint8)
        tensors[f"{k}.ego_dims"] = np.ascontiguousarray(c.ego_dims, dtype=np.float32)
        if c.map is not None:
            verts, ring_len, poly_rings = [], [], []
            for ext, holes in c.map:
                poly_rings.append(1 + len(holes))
                for ring in [ext, *holes]:
                    ring_len.append(len(ring))
                    verts.extend(ring)
            tensors[f"{k}.map_vertices"] = np.asarray(verts, dtype=np.float32).reshape(-1, 2)
            tensors[f"{k}.map_ring_len"] = np.asarray(ring_len, dtype=np.int32)
            tensors[f"{k}.map_poly_rings"] = np.asarray(poly_rings, dtype=np.int32)
        if c.camera is not None:
            tensors[f"{k}.camera"] = np.ascontiguousarray(c.camera, dtype=np.uint8)
        for field in ("agent_dependence", "agent_dependence_key"):
            if getattr(c, field) is not None:
                tensors[f"{k}.{field}"] = np.asarray(getattr(c, field), dtype=np.float32).reshape(())
        metas.append(
            {
                "id": c.id,
                "scenario": c.scenario,
                "rationale": c.rationale,
                "agents": int(c.agent_states.shape[0]),
                "has_map": c.map is not None,
                "has_camera": c.camera is not None,
                "has_agent_dependence": c.agent_dependence is not None,
                "has_agent_dependence_key": c.agent_dependence_key is not None,
            }
        )
    meta = {"format_version": FORMAT_VERSION, "split": split, "clips": metas}
    return st_save(tensors, metadata={"lcdrive": json.dumps(meta, separators=(",", ":"))})


def _quantile(v: list[float], q: float) -> float:
    """Linear interpolation between order statistics of ascending `v` (numpy's default)."""
    pos = q * (len(v) - 1)
    lo = int(np.floor(pos))
    hi = min(lo + 1, len(v) - 1)
    return v[lo] + (v[hi] - v[lo]) * (pos - lo)


def dependence_stats(values: list[tuple], threshold_m: float) -> dict:
    """`DependenceStats::of` of (agent_dependence, agent_dependence_key) pairs, in order."""
    # f32 values widened to f64 and summed in order, like the Rust side, so the numbers agree.
    known = [float(np.float32(a)) for a, _ in values if a is not None]
    keys = [float(np.float32(k)) for _, k in values if k is not None]
    srt = sorted(known)
    mean = lambda v: sum(v) / len(v) if v else None  # noqa: E731
    return {
        "clips": len(known),
        "unknown": len(values) - len(known),
        "mean": mean(known),
        "median": _quantile(srt, 0.5) if srt else None,
        "p90": _quantile(srt, 0.9) if srt else None,
        "interactive": sum(d > threshold_m for d in known) / len(known) if known else None,
        "key_clips": len(keys),
        "key_mean": mean(keys),
    }


def dependence_table(rows: list[tuple], threshold_m: float) -> dict | None:
    """`DependenceTable::of_values` of (scenario, agent_dependence, agent_dependence_key) rows."""
    if all(r[1] is None for r in rows):
        return None
    per: dict[str, list] = {}
    for sc, a, k in rows:
        per.setdefault(sc, []).append((a, k))
    return {
        "threshold_m": float(threshold_m),
        "overall": dependence_stats([(a, k) for _, a, k in rows], threshold_m),
        "scenarios": {sc: dependence_stats(v, threshold_m) for sc, v in sorted(per.items())},
    }


def atomic_write(path: Path, data: bytes) -> None:
    """Write via a temporary file in the same directory and rename (like `fsutil::atomic_write`)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class DatasetWriter:
    """Collects clips per split, writes shards of `shard_size` clips and the manifest."""

    def __init__(
        self, out: Path, generator: str, seed: int, generator_config, camera_names, shard_size, interactive_threshold_m=1.0
    ):
        self.out = Path(out)
        self.generator = generator
        self.seed = int(seed)
        self.generator_config = generator_config
        self.camera_names = list(camera_names)
        self.shard_size = int(shard_size)
        self.pending: dict[str, list[Clip]] = {}
        self.splits: dict[str, dict] = {}
        # Per split, every clip's (scenario, agent_dependence, agent_dependence_key) in write order.
        self.dependence: dict[str, list] = {}
        self.interactive_threshold_m = float(interactive_threshold_m)
        # The manifest's `camera`: the geometry of the first clip with frames (the reader checks
        # every clip against it).
        self.camera: dict | None = None

    def add(self, split: str, clip: Clip) -> None:
        clip.validate()
        if clip.camera is not None and self.camera is None:
            cameras, frames, height, width = (int(x) for x in clip.camera.shape[:4])
            self.camera = {"cameras": cameras, "frames": frames, "height": height, "width": width}
        self.pending.setdefault(split, []).append(clip)
        if len(self.pending[split]) >= self.shard_size:
            self._flush(split)

    def _flush(self, split: str) -> None:
        clips = self.pending.pop(split, [])
        if not clips:
            return
        info = self.splits.setdefault(split, {"clips": 0, "shards": [], "scenarios": {}})
        data = encode_shard(split, clips)
        rel = f"{split}/shard_{len(info['shards']):05d}.safetensors"
        atomic_write(self.out / rel, data)
        for c in clips:
            info["scenarios"][c.scenario] = info["scenarios"].get(c.scenario, 0) + 1
            self.dependence.setdefault(split, []).append((c.scenario, c.agent_dependence, c.agent_dependence_key))
        info["clips"] += len(clips)
        info["shards"].append(
            {"file": rel, "clips": len(clips), "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
        )

    def finish(self) -> dict:
        for split in list(self.pending):
            self._flush(split)
        for split, rows in self.dependence.items():
            table = dependence_table(rows, self.interactive_threshold_m)
            if table is not None:
                self.splits[split]["agent_dependence"] = table
        manifest = {
            "format_version": FORMAT_VERSION,
            "generator": self.generator,
            "seed": self.seed,
            "generator_config": self.generator_config,
            "camera_names": self.camera_names,
            **({"camera": self.camera} if self.camera is not None else {}),
            "splits": {
                s: {**i, "scenarios": dict(sorted(i["scenarios"].items()))} for s, i in sorted(self.splits.items())
            },
        }
        atomic_write(self.out / "manifest.json", json.dumps(manifest, indent=2).encode())
        return manifest
