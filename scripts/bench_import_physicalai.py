#!/usr/bin/env python3
"""Importer throughput (BENCHMARKS.md "Real-data importer").

    python3 scripts/bench_import_physicalai.py [--copies 20] [--workers 1,2]

1. Fixture mirror with COPIES copies of the three good clips (+ the six broken ones), imported
   with each worker count: clips/min as the importer reports it (wall clock, whole run).
2. Real-size video cost, which the 160x64 fixture videos do not show: two 1920x1080 H.264
   30 fps clips (6 s, GOP 30, B-frames) decoded at the 4 frames t0-0.3 .. t0 (t0 = 5.1 s) and
   resized to 512x320, timed with the importer's own `decode_frames`.
"""

from __future__ import annotations

import argparse
import io
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import av
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import import_physicalai as ip  # noqa: E402


def hd_video(seconds: float = 6.0) -> bytes:
    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (1080, 1920, 3), dtype=np.uint8)
    buf = io.BytesIO()
    with av.open(buf, "w", format="mp4") as out:
        s = out.add_stream("libx264", rate=30)
        s.width, s.height, s.pix_fmt = 1920, 1080, "yuv420p"
        s.options = {"crf": "23", "preset": "ultrafast", "g": "30", "bframes": "2"}
        for i in range(int(seconds * 30)):
            img = np.roll(base, 8 * i, axis=1)  # moving texture: real inter-frame prediction work
            for p in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                out.mux(p)
        for p in s.encode():
            out.mux(p)
    return buf.getvalue()


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--copies", type=int, default=20)
    ap.add_argument("--workers", default="1,2")
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="pai_bench_"))
    subprocess.run([sys.executable, str(HERE / "make_pai_fixture.py"), str(tmp / "m"), str(a.copies)], check=True)
    for w in [int(x) for x in a.workers.split(",")]:
        out = tmp / f"out{w}"
        subprocess.run([sys.executable, str(HERE / "import_physicalai.py"), str(tmp / "m"), "--out", str(out),
                        "--set", "camera.frames=4", "--workers", str(w)], check=True, capture_output=True)
        rep = json.loads((out / "import_report.json").read_text())
        print(f"fixture: {rep['imported']} clips ({rep['skipped']} skipped), workers {w}: "
              f"{rep['elapsed_s']:.2f} s, {rep['clips_per_min']} clips/min")
    video = hd_video()
    idx = [int(t * 30) for t in (4.8, 4.9, 5.0, 5.1)]
    ip.decode_frames(video, idx, 512, 320, "crop", "warm-up")
    for mode in ("crop", "stretch"):
        n = 5
        t = time.perf_counter()
        for _ in range(n):
            ip.decode_frames(video, idx, 512, 320, mode, "bench")
        per_cam = (time.perf_counter() - t) / n
        print(f"1080p decode+{mode} to 512x320, 4 frames at t0=5.1 s: {per_cam * 1000:.0f} ms/camera, "
              f"{2 * per_cam * 1000:.0f} ms/clip for 2 cameras -> <= {60 / (2 * per_cam):.0f} clips/min/worker on video alone")
    return 0


if __name__ == "__main__":
    sys.exit(main())
