"""The pseudo-geometry of `epirank dataset pseudo-geometry`, in OpenCV's own
Python binding on one core: per instance of a manifest, SIFT once per image
(decoded to grey by cv2.imread), then for every ordered pair of its views
brute-force L2 k=2 matching with Lowe's ratio test and a mutual check, and
cv2.findFundamentalMat(..., cv2.USAC_MAGSAC, threshold, confidence, iters).
Prints one JSON line: pairs, reliable, ms per pair, and per-pair results
keyed by (image1, image2) when --dump is given.
"""
import argparse
import json
import os
import time

import cv2
import numpy as np

ap = argparse.ArgumentParser()
ap.add_argument("--manifest", required=True)
ap.add_argument("--ratio", type=float, default=0.8)
ap.add_argument("--threshold", type=float, default=1.0)
ap.add_argument("--confidence", type=float, default=0.999)
ap.add_argument("--max-iters", type=int, default=10000)
ap.add_argument("--contrast-threshold", type=float, default=0.04)
ap.add_argument("--dump")
a = ap.parse_args()
cv2.setNumThreads(1)

root = os.path.dirname(a.manifest)
info = os.path.join(root, "dataset.json")
if os.path.exists(info):
    r = json.load(open(info))["root"]
    root = r if os.path.isabs(r) else os.path.join(root, r)
by = {}
order = []
for line in open(a.manifest):
    if not line.strip():
        continue
    rec = json.loads(line)
    if rec["instance"] not in by:
        by[rec["instance"]] = []
        order.append(rec["instance"])
    by[rec["instance"]].append(rec["path"])

sift = cv2.SIFT_create(0, 3, a.contrast_threshold, 10.0, 1.6)
bf = cv2.BFMatcher(cv2.NORM_L2, crossCheck=False)
pairs, reliable, out = 0, 0, {}
t0 = time.perf_counter()
for inst in order:
    paths = by[inst]
    if len(paths) < 2:
        continue
    feats = []
    for p in paths:
        g = cv2.imread(os.path.join(root, p), cv2.IMREAD_GRAYSCALE)
        kp, d = sift.detectAndCompute(g, None)
        feats.append((np.float32([k.pt for k in kp]).reshape(-1, 2), d))
    for i in range(len(paths)):
        for j in range(len(paths)):
            if i == j:
                continue
            pairs += 1
            (p1, d1), (p2, d2) = feats[i], feats[j]
            good = []
            if d1 is not None and d2 is not None and len(d1) >= 2 and len(d2) >= 2:
                back = {m[0].queryIdx: m[0].trainIdx for m in bf.knnMatch(d2, d1, k=1) if m}
                for m in bf.knnMatch(d1, d2, k=2):
                    if len(m) == 2 and m[0].distance < a.ratio * m[1].distance:
                        if back.get(m[0].trainIdx) == m[0].queryIdx:
                            good.append((m[0].queryIdx, m[0].trainIdx))
            n, inl, ok = len(good), 0, False
            if n >= 8:
                x1 = p1[[g[0] for g in good]]
                x2 = p2[[g[1] for g in good]]
                try:
                    f, mask = cv2.findFundamentalMat(
                        x1, x2, cv2.USAC_MAGSAC, a.threshold, a.confidence, a.max_iters
                    )
                except cv2.error:  # newer OpenCV raises where 4.x returns no model
                    f, mask = None, None
                if f is not None and f.shape == (3, 3):
                    inl = int(mask.sum()) if mask is not None else 0
                    ok = n > 20 and inl > 0.2 * n
            reliable += ok
            out[f"{paths[i]}|{paths[j]}"] = [n, inl, ok]
dt = time.perf_counter() - t0
res = {"opencv": cv2.__version__, "pairs": pairs, "reliable": reliable, "ms_per_pair": 1e3 * dt / max(pairs, 1)}
print(json.dumps(res))
if a.dump:
    json.dump(out, open(a.dump, "w"))
