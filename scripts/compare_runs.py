#!/usr/bin/env python3
"""Compare two output trees of `lcdrive reproduce` written at the same path (run the two
binaries one after the other into the same --out, moving the first tree aside): every
.safetensors and .png byte for byte, every .json/.jsonl after dropping wall-clock fields (eval
and step timings change from run to run). Logs, RESULTS.md and timings.json are skipped.

    python3 scripts/compare_runs.py OLD_TREE NEW_TREE
"""
import json
import os
import re
import sys

TIMING = re.compile(r"(seconds|per_s|_s$|wall|elapsed|time|ms$)")


def norm(x):
    if isinstance(x, dict):
        return {k: norm(v) for k, v in x.items() if not TIMING.search(k)}
    if isinstance(x, list):
        return [norm(v) for v in x]
    return x


def load(p):
    with open(p) as f:
        if p.endswith(".jsonl"):
            return [norm(json.loads(line)) for line in f if line.strip()]
        return norm(json.load(f))


def main(a, b):
    bad, n = 0, 0
    for dp, _, fs in os.walk(a):
        for f in sorted(fs):
            if f.endswith(".log") or f in ("RESULTS.md", "timings.json"):
                continue
            pa = os.path.join(dp, f)
            rel = os.path.relpath(pa, a)
            pb = os.path.join(b, rel)
            n += 1
            if not os.path.exists(pb):
                print("missing", rel)
                bad += 1
            elif f.endswith((".json", ".jsonl")):
                if load(pa) != load(pb):
                    print("json differs", rel)
                    bad += 1
            elif open(pa, "rb").read() != open(pb, "rb").read():
                print("bytes differ", rel)
                bad += 1
    print(f"{n} files compared, {bad} differ")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2]))
