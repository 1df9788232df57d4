#!/usr/bin/env python3
"""End-to-end test of the PhysicalAI-AV importer on the fixture mirror (run by .ci/run).

    python3 scripts/test_import_physicalai.py [--lcdrive target/release/lcdrive]

Generates the fixture (scripts/make_pai_fixture.py) in a temp dir, imports it, and checks the
shards (read back with the `safetensors` package, independent of the importer's writer) against
values computed by hand from the fixture's closed-form motion: ego poses / speed / accel on a
circle and on a straight accelerating run, every agent's rig(t0) state and valid mask, the
self-label drop, class mapping, frame selection (frame indices decoded from the pixels), crop vs
stretch, CoC text (`coc` and `cot`), drivable area, the skip list, determinism; then runs
`lcdrive data inspect` on the result. Prints `N passed, M failed`; exits 1 on any failure.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import subprocess
import sys
import tempfile
import traceback
from pathlib import Path

import numpy as np
from safetensors import safe_open

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import make_pai_fixture as fx  # noqa: E402

IMPORTER = HERE / "import_physicalai.py"
T0 = 5_100_000
GRID = (np.arange(80) - 15) * 0.1  # seconds relative to t0
W, H = 64, 40

results = []


class SkipTest(Exception):
    pass


def test(fn):
    try:
        fn()
        results.append((fn.__name__, None))
        print(f"ok   {fn.__name__}")
    except SkipTest as e:
        results.append((fn.__name__, "skip"))
        print(f"skip {fn.__name__}: {e}")
    except Exception:
        results.append((fn.__name__, traceback.format_exc()))
        print(f"FAIL {fn.__name__}\n{traceback.format_exc()}")
    return fn


def close(a, b, tol, what):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    assert a.shape == b.shape, f"{what}: shape {a.shape} vs {b.shape}"
    err = np.abs(a - b).max() if a.size else 0.0
    assert err <= tol, f"{what}: max error {err:.3g} > {tol}\n got {a}\n want {b}"


def run_import(mirror: Path, out: Path, *args) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(IMPORTER), str(mirror), "--out", str(out), *args]
    return subprocess.run(cmd, capture_output=True, text=True)


def load(out: Path) -> dict[str, dict]:
    """clip id -> {split, scenario, rationale, has_map, fields...}, checking the manifest's checksums."""
    man = json.loads((out / "manifest.json").read_text())
    clips = {}
    for split, info in man["splits"].items():
        for sh in info["shards"]:
            p = out / sh["file"]
            data = p.read_bytes()
            assert len(data) == sh["bytes"] and hashlib.sha256(data).hexdigest() == sh["sha256"], p
            with safe_open(str(p), "np") as f:
                meta = json.loads(f.metadata()["lcdrive"])
                assert meta["split"] == split and meta["format_version"] == 1
                for j, m in enumerate(meta["clips"]):
                    k = f"c{j:05d}"
                    d = {n.split(".", 1)[1]: f.get_tensor(n) for n in f.keys() if n.startswith(k + ".")}
                    clips[m["id"]] = {**m, **d, "split": split}
    return clips


# ---------------------------------------------------------------------------------------------
# Hand-computed expectations from the fixture's closed form


def ego_rel(motion: str, t0: float, dts) -> np.ndarray:
    """x, y, yaw of the ego at t0 + dt in rig(t0)."""
    x0, y0, yaw0, *_ = fx.ego_pose(motion, t0)
    out = []
    for dt in dts:
        x, y, yaw, *_ = fx.ego_pose(motion, t0 + dt)
        c, s = math.cos(yaw0), math.sin(yaw0)
        out.append([c * (x - x0) + s * (y - y0), -s * (x - x0) + c * (y - y0), yaw - yaw0])
    return np.array(out)


def expected_agents(motion: str, t0: float, max_gap=0.5):
    """Per non-ego track: (class, states [80,7], valid [80])."""
    x0, y0, yaw0, *_ = fx.ego_pose(motion, t0)
    c, s = math.cos(yaw0), math.sin(yaw0)
    classes = {"automobile": 0, "heavy_truck": 1, "bus": 1, "person": 2, "rider": 3, "protruding_object": 4}
    out = []
    for tid, (cls, fn, (ln, wd), spans) in fx.agents_for(motion).items():
        if fn is None:
            continue  # the self-label: must be dropped
        obs = fx.obstacle_times(spans)
        states = np.zeros((80, 7))
        valid = np.zeros(80, bool)
        for k, dt in enumerate(GRID):
            g = round(t0 + dt, 6)
            # Inside the observed range and not inside a gap longer than max_gap.
            before, after = obs[obs <= g + 1e-9], obs[obs >= g - 1e-9]
            if len(before) == 0 or len(after) == 0 or after[0] - before[-1] > max_gap + 1e-9:
                continue
            ax, ay, ayaw = fn(g)
            # Linear motion: the velocity is the time derivative (central difference is exact).
            bx, by, _ = fn(g + 1e-3)
            vx, vy = (bx - ax) / 1e-3, (by - ay) / 1e-3
            states[k] = [c * (ax - x0) + s * (ay - y0), -s * (ax - x0) + c * (ay - y0),
                         math.atan2(math.sin(ayaw - yaw0), math.cos(ayaw - yaw0)), ln, wd,
                         c * vx + s * vy, -s * vx + c * vy]
            valid[k] = True
        if valid.any():  # a track entirely outside the window is not stored
            out.append((classes.get(cls, 5), states, valid))
    return out


def match_agents(clip, want, what):
    got_s, got_c, got_v = clip["agent_states"], clip["agent_class"], clip["agent_valid"].astype(bool)
    assert len(got_c) == len(want), f"{what}: {len(got_c)} agents, want {len(want)}"
    used = set()
    for cls, st, va in want:
        cands = [i for i in range(len(got_c)) if i not in used and got_c[i] == cls and np.array_equal(got_v[i], va)]
        assert cands, f"{what}: no stored agent of class {cls} with valid mask {va.astype(int)}"
        def err(i):
            d = got_s[i][va] - st[va]
            d[:, 2] = (d[:, 2] + np.pi) % (2 * np.pi) - np.pi  # yaw: compare as angles
            return np.abs(d).max()

        i = min(cands, key=err)
        used.add(i)
        assert err(i) <= 2e-3, f"{what}: agent class {cls}: max error {err(i):.3g}\n got {got_s[i][va]}\n want {st[va]}"
        assert np.all(got_s[i][~va] == 0), f"{what}: invalid rows must be zero"


def frame_index_from_pixels(img: np.ndarray, mode: str) -> tuple[int, int, bool]:
    """(frame index, camera 0/1, red strip visible) read from one resized frame."""

    def col(x):  # source column centre -> output column
        if mode == "crop":
            cw = round(fx.VIDEO_H * W / H)
            x0 = (fx.VIDEO_W - cw) // 2
            return int(round((x + 0.5 - x0) * W / cw - 0.5))
        return int(round((x + 0.5) * W / fx.VIDEO_W - 0.5))

    top, bottom = H // 4, 3 * H // 4
    idx = 0
    for k in range(8):
        xc = fx.BITS_X0 + fx.BIT_W * k + fx.BIT_W / 2 - 0.5
        v = int(img[top, col(xc)].mean())
        assert v < 60 or v > 195, f"bit {k}: ambiguous value {v}"
        idx |= (v > 128) << k
    cam = int(img[bottom, col(fx.BITS_X0 + 4 * fx.BIT_W)].mean() > 128)
    r, g, b = img[top, 1].astype(int)
    return idx, cam, bool(r > 180 and g < 80 and b < 80)


def expected_frame(cam: str, req_us: int) -> int:
    ts = fx.frame_timestamps(cam, 6.0)
    best = -1
    for i, t in enumerate(ts):  # the last frame whose end timestamp is at or before the request
        if t <= req_us:
            best = i
    return best


# ---------------------------------------------------------------------------------------------


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--lcdrive", default=str(HERE.parent / "target" / "release" / "lcdrive"))
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="pai_test_"))
    mirror, out = tmp / "mirror", tmp / "out"
    fx.make_fixture(mirror)
    base = ["--set", "camera.frames=4", "--set", f"camera.width={W}", "--set", f"camera.height={H}", "--set", "data.shard_size=2"]
    r = run_import(mirror, out, *base, "--drivable", str(mirror / "drivable"))
    print(r.stdout, r.stderr)
    assert r.returncode == 0, "main import failed"
    clips = load(out)
    report = json.loads((out / "import_report.json").read_text())

    @test
    def imports_good_clips_into_dataset_splits():
        assert sorted(clips) == ["circle", "plain", "straight"], sorted(clips)
        assert clips["circle"]["split"] == "train" and clips["straight"]["split"] == "val" and clips["plain"]["split"] == "val"
        man = json.loads((out / "manifest.json").read_text())
        assert man["generator"] == "lcdrive-import-physicalai"
        assert man["camera_names"] == ["camera_front_wide_120fov", "camera_front_tele_30fov"]
        assert man["splits"]["val"]["clips"] == 2 and len(man["splits"]["val"]["shards"]) == 1

    @test
    def skip_list_names_every_mess():
        want = {"bad_presence": "feature_absent", "bad_egowindow": "egomotion_window", "bad_video_ts": "video_short",
                "bad_video_mp4": "video_short", "bad_zip": "corrupt_member", "bad_partial": "file_absent"}
        got = {s["clip_id"]: s["reason"] for s in report["skipped_clips"]}
        assert got == want, got
        assert report["skip_counts"] == {"corrupt_member": 1, "egomotion_window": 1, "feature_absent": 1, "file_absent": 1, "video_short": 2}
        assert report["imported"] == 3 and report["skipped"] == 6
        for s in report["skipped_clips"]:
            assert s["clip_id"] in r.stdout and s["reason"] in r.stdout, f"{s} not printed"
        details = {s["clip_id"]: s["detail"] for s in report["skipped_clips"]}
        assert "camera_front_tele_30fov" in details["bad_presence"]
        assert "bad_zip.egomotion.parquet" in details["bad_zip"] and "CRC" in details["bad_zip"]
        assert "egomotion.chunk_0001.zip" in details["bad_partial"]

    @test
    def ego_on_circle_matches_closed_form():
        c = clips["circle"]
        close(c["ego_hist"][:, :3], ego_rel("circle", 5.1, GRID[:16]), 1e-4, "circle ego_hist xy/yaw")
        close(c["ego_future"], ego_rel("circle", 5.1, GRID[16:]), 1e-4, "circle ego_future")
        close(c["ego_hist"][:, 3], np.full(16, 10.0), 1e-3, "circle speed")
        close(c["ego_hist"][:, 4], np.full(16, 0.1), 1e-4, "circle yaw rate")
        close(c["ego_hist"][:, 5], np.zeros(16), 2e-2, "circle longitudinal accel")
        close(c["ego_hist"][15], [0, 0, 0, 10, 0.1, 0], 2e-2, "t0 row is the origin")

    @test
    def ego_straight_accelerating_matches_closed_form():
        c = clips["straight"]
        close(c["ego_hist"][:, :3], ego_rel("straight", 5.1, GRID[:16]), 1e-4, "straight ego_hist")
        close(c["ego_future"], ego_rel("straight", 5.1, GRID[16:]), 1e-4, "straight ego_future")
        close(c["ego_hist"][:, 3], 5.0 + 0.5 * (5.1 + GRID[:16]), 1e-3, "straight speed")
        close(c["ego_hist"][:, 5], np.full(16, 0.5), 1e-2, "straight accel")
        close(c["ego_future"][-1], [ego_rel("straight", 5.1, [6.4])[0][0], 0, 0], 1e-4, "end pose")

    @test
    def agents_moved_to_rig_t0_with_valid_masks():
        match_agents(clips["circle"], expected_agents("circle", 5.1), "circle")
        match_agents(clips["straight"], expected_agents("straight", 5.1), "straight")

    @test
    def self_label_dropped_and_classes_mapped():
        assert report["agents"]["ego_self_label_tracks_dropped"] == 5, report["agents"]
        assert sorted(clips["circle"]["agent_class"].tolist()) == [0, 1, 2, 3, 4, 5]
        assert sorted(clips["straight"]["agent_class"].tolist()) == [0, 1]
        assert report["agents"]["class_counts"]["mystery_class"] == 1
        assert report["agents"]["obstacle_rows_bad_values"] == 2, report["agents"]
        assert report["agents"]["obstacle_rows_outside_egomotion"] == 1, report["agents"]

    @test
    def agents_sorted_nearest_first():
        c = clips["circle"]
        st, va = c["agent_states"], c["agent_valid"].astype(bool)
        # Distance at t0, or the closest approach for a track not seen at t0.
        d = [math.hypot(*s[15, :2]) if v[15] else np.hypot(s[v, 0], s[v, 1]).min() for s, v in zip(st, va)]
        assert d == sorted(d) and not all(va[:, 15]), d

    @test
    def ego_dims_from_vehicle_dimensions():
        close(clips["circle"]["ego_dims"], [4.9, 2.1, 1.35], 1e-6, "ego_dims")

    @test
    def camera_frames_at_or_before_requested_times_crop():
        for cid in ("circle", "straight"):
            cam = clips[cid]["camera"]
            assert cam.shape == (2, 4, H, W, 3) and cam.dtype == np.uint8, cam.shape
            for ci, name in enumerate(fx.CAMERAS):
                for fi in range(4):
                    req = T0 - (3 - fi) * 100_000
                    idx, camid, red = frame_index_from_pixels(cam[ci, fi], "crop")
                    assert idx == expected_frame(name, req), f"{cid} {name} frame {fi}: index {idx}, want {expected_frame(name, req)}"
                    assert camid == ci and not red, f"{cid} {name} frame {fi}: camera {camid}, red strip {red}"

    @test
    def stretch_keeps_the_whole_field_of_view():
        o2 = tmp / "stretch"
        r2 = run_import(mirror, o2, *base, "--clips", "straight", "--resize", "stretch")
        assert r2.returncode == 0, r2.stdout + r2.stderr
        cam = load(o2)["straight"]["camera"]
        for ci, name in enumerate(fx.CAMERAS):
            idx, camid, red = frame_index_from_pixels(cam[ci, 3], "stretch")
            assert idx == expected_frame(name, T0) and camid == ci and red, (idx, camid, red)

    @test
    def coc_text_attached_empty_counted():
        assert clips["circle"]["rationale"] == fx.EVENTS["circle"][0][2]
        assert clips["straight"]["rationale"] is None and clips["plain"]["rationale"] is None
        assert report["coc_text"] == {"attached": 1, "empty": 1, "absent": 1}, report["coc_text"]

    @test
    def drivable_area_moved_to_rig_t0():
        s = clips["straight"]
        assert s["has_map"] and not clips["circle"]["has_map"] and not clips["plain"]["has_map"]
        x0 = fx.ego_pose("straight", 5.1)[0]
        area = fx.drivable_area_anchor()["polygons"][0]
        want = np.array(area["exterior"] + area["holes"][0], np.float64) - [x0, 0.0]
        close(s["map_vertices"], want, 1e-4, "map vertices")
        assert s["map_ring_len"].tolist() == [4, 4] and s["map_poly_rings"].tolist() == [2]
        assert report["drivable_area"] == {"with_map": 1, "without_map_offroad_not_computable": 2}

    @test
    def scenario_rule():
        assert clips["circle"]["scenario"] == "General Driving"
        assert clips["straight"]["scenario"] == "Lead Vehicle Following"

    @test
    def import_is_deterministic():
        o2 = tmp / "again"
        r2 = run_import(mirror, o2, *base, "--drivable", str(mirror / "drivable"), "--workers", "2")
        assert r2.returncode == 0, r2.stderr
        assert (o2 / "manifest.json").read_bytes() == (out / "manifest.json").read_bytes()

    @test
    def event_t0s_from_reasoning_table():
        o2 = tmp / "events"
        r2 = run_import(mirror, o2, *base, "--no-cameras", "--t0", "events", "--clips", "circle,straight,plain")
        assert r2.returncode == 0, r2.stdout + r2.stderr
        c2 = load(o2)
        assert sorted(c2) == ["circle@5100000", "circle@9000000", "straight@5000000"], sorted(c2)
        c = c2["circle@9000000"]
        assert c["rationale"] == fx.EVENTS["circle"][1][2] and not c["has_camera"]
        close(c["ego_future"], ego_rel("circle", 9.0, GRID[16:]), 1e-4, "event t0 ego_future")
        match_agents(c, expected_agents("circle", 9.0), "circle@9.0")
        rep = json.loads((o2 / "import_report.json").read_text())
        assert rep["skip_counts"] == {"no_events": 1} and rep["coc_text"]["empty"] == 1, rep

    @test
    def cot_key_accepted():
        m2 = tmp / "mirror_cot"
        import shutil

        shutil.copytree(mirror, m2)
        fx.write_reasoning(m2, "cot")
        o2 = tmp / "cot"
        r2 = run_import(m2, o2, *base, "--no-cameras", "--clips", "circle")
        assert r2.returncode == 0, r2.stderr
        assert load(o2)["circle"]["rationale"] == fx.EVENTS["circle"][0][2]

    @test
    def max_agents_keeps_the_nearest():
        o2 = tmp / "max2"
        r2 = run_import(mirror, o2, *base, "--no-cameras", "--clips", "circle", "--set", "data.max_agents=2")
        assert r2.returncode == 0, r2.stderr
        c = load(o2)["circle"]
        full = clips["circle"]
        close(c["agent_states"], full["agent_states"][:2], 0, "the two nearest")
        assert json.loads((o2 / "import_report.json").read_text())["agents"]["tracks_beyond_max_agents"] == 4

    @test
    def clear_errors_on_bad_input():
        r2 = run_import(tmp, tmp / "x")
        assert r2.returncode != 0 and "features.csv" in r2.stderr, r2.stderr
        r2 = run_import(mirror, tmp / "x", "--clips", "nope")
        assert r2.returncode != 0 and "nope" in r2.stderr, r2.stderr
        r2 = run_import(mirror, tmp / "x", "--clips", "bad_zip")
        assert r2.returncode == 1 and "no clip could be imported" in r2.stderr, r2.stderr
        r2 = run_import(mirror, tmp / "x", "--set", "camera.width=wide")
        assert r2.returncode != 0 and "camera.width" in r2.stderr, r2.stderr
        r2 = run_import(mirror, tmp / "x", "--set", "camera.widht=32")
        assert r2.returncode != 0 and "camera.widht" in r2.stderr, r2.stderr

    @test
    def lcdrive_inspect_validates_the_shards():
        exe = Path(a.lcdrive)
        assert exe.is_file(), f"{exe} not built (cargo build --release)"
        r2 = subprocess.run([str(exe), "data", "inspect", "--data", str(out)], capture_output=True, text=True)
        assert r2.returncode == 0, r2.stdout + r2.stderr
        assert r2.stdout.count("all validated") == 2 and "2 cams × 4 frames × 40×64" in r2.stdout, r2.stdout
        # No simulator behind logged drives: the agent dependence is unknown, and said so.
        assert r2.stdout.count("agent dependence: unknown for all") == 2, r2.stdout
        assert all("agent_dependence" not in i for i in json.loads((out / "manifest.json").read_text())["splits"].values())
        print(r2.stdout)

    @test
    def shard_writer_mirrors_agent_dependence():
        # The mirror's optional scalars and manifest table, read back by `lcdrive data inspect`.
        sys.path.insert(0, str(HERE))
        import lcdrive_shards as ls

        exe = Path(a.lcdrive)
        c0 = next(iter(load(out).values()))

        def clip(i, dep, key):
            return ls.Clip(
                id=f"d{i}", scenario=["Cut-In", "Merging", "Cut-In", "General Driving"][i],
                ego_hist=c0["ego_hist"], ego_future=c0["ego_future"], agent_states=c0["agent_states"],
                agent_class=c0["agent_class"], agent_valid=c0["agent_valid"].astype(bool), ego_dims=c0["ego_dims"],
                agent_dependence=dep, agent_dependence_key=key,
            )

        d = tmp / "dep"
        w = ls.DatasetWriter(d, "test", 0, {}, [], 3)
        for i, (dep, key) in enumerate([(2.5, 0.5), (0.25, None), (None, None), (1.0, None)]):
            w.add("val", clip(i, dep, key))
        man = w.finish()
        t = man["splits"]["val"]["agent_dependence"]
        o = dict(t["overall"])
        close(o.pop("p90"), 2.2, 1e-12, "p90 of 0.25, 1, 2.5")
        assert o == {"clips": 3, "unknown": 1, "mean": 1.25, "median": 1.0, "interactive": 1 / 3,
                     "key_clips": 1, "key_mean": 0.5}, t["overall"]
        assert t["scenarios"]["Cut-In"]["unknown"] == 1 and t["threshold_m"] == 1.0, t
        with safe_open(str(d / "val/shard_00000.safetensors"), "np") as f:
            assert f.get_tensor("c00000.agent_dependence").shape == () and "c00001.agent_dependence_key" not in f.keys()
        r2 = subprocess.run([str(exe), "data", "inspect", "--data", str(d)], capture_output=True, text=True)
        assert r2.returncode == 0, r2.stdout + r2.stderr
        overall = [ln.split() for ln in r2.stdout.splitlines() if ln.strip().startswith("Overall")]
        assert overall == [["Overall", "3", "1", "1.25", "1.00", "2.20", "33", "%", "0.50"]], r2.stdout
        try:
            clip(0, float("nan"), None).validate()
            raise AssertionError("a NaN agent dependence was accepted")
        except ValueError as e:
            assert "agent_dependence" in str(e), e

    @test
    def lcdrive_eval_constant_velocity_on_imported_data():
        exe = Path(a.lcdrive)
        h = subprocess.run([str(exe), "eval", "--help"], capture_output=True, text=True)
        if "--planner" not in h.stdout:
            raise SkipTest("this lcdrive has no `eval --planner` yet (issue #3)")
        ev = tmp / "eval"
        r2 = subprocess.run([str(exe), "eval", "--data", str(out), "--split", "val", "--planner", "constant-velocity",
                             "--out", str(ev)], capture_output=True, text=True)
        assert r2.returncode == 0, r2.stdout + r2.stderr
        o = json.loads((ev / "eval.json").read_text())["overall"]
        # Both val clips accelerate at 0.5 m/s^2 along x: constant velocity misses by 0.25 tau^2,
        # so FDE = 0.25 * 6.4^2 = 10.24 m and ADE = 0.25 * mean(tau^2, tau = 0.1 .. 6.4) = 3.49375 m.
        close([o["fde"], o["ade"]], [10.24, 0.25 * np.mean((0.1 * np.arange(1, 65)) ** 2)], 1e-3, "constant-velocity FDE/ADE")
        assert o["clips"] == 2 and o.get("no_map_clips") == 1, o  # `plain` has no drivable area

    failed = [n for n, e in results if e and e != "skip"]
    skipped = [n for n, e in results if e == "skip"]
    print(f"{len(results) - len(failed) - len(skipped)} passed, {len(failed)} failed" + (f", {len(skipped)} skipped" if skipped else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
