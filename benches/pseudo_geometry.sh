#!/usr/bin/env bash
# Pseudo-geometry time per pair: `epirank dataset pseudo-geometry --threads 1`
# against the same pipeline in OpenCV's own Python binding on one core, on
# the same manifest, back to back; prints both, the ratio, and how often
# the two agree on reliability.
#   bash benches/pseudo_geometry.sh [manifest]   (default runs/co3d-retrieve/train.jsonl)
# Needs `bash scripts/setup.sh` and `cargo build --release -p epirank`;
# installs opencv-python-headless 4.10 (the 4.x series of Debian's 4.6) into
# .venv when missing.
set -euo pipefail
cd "$(dirname "$0")/.."
manifest=${1:-runs/co3d-retrieve/train.jsonl}
if ! .venv/bin/python -c 'import cv2, sys; sys.exit(0 if cv2.__version__.startswith("4.") else 1)' 2>/dev/null; then
  .venv/bin/python -m pip install --quiet --disable-pip-version-check "opencv-python-headless==4.10.0.84"
fi
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
target/release/epirank dataset pseudo-geometry --manifest "$manifest" --out "$tmp/pg.json" --threads 1 >/dev/null
.venv/bin/python benches/pseudo_geometry_opencv.py --manifest "$manifest" --dump "$tmp/cv.json" > "$tmp/cv-summary.json"
python3 - "$tmp/pg.json" "$tmp/cv.json" "$tmp/cv-summary.json" <<'PY'
import json, sys
pg = json.load(open(sys.argv[1]))
cv = json.load(open(sys.argv[2]))
cs = json.load(open(sys.argv[3]))
s = pg["summary"]
same = sum(1 for p in pg["pairs"] if cv[f"{p['image1']}|{p['image2']}"][2] == p["reliable"])
print(f"epirank (Debian OpenCV 4.6 via the opencv crate): {s['pairs']} pairs, {s['reliable']} reliable, {s['ms_per_pair']:.2f} ms per pair on one core")
print(f"OpenCV {cs['opencv']} Python binding:              {cs['pairs']} pairs, {cs['reliable']} reliable, {cs['ms_per_pair']:.2f} ms per pair on one core")
print(f"ratio epirank / OpenCV Python: {s['ms_per_pair'] / cs['ms_per_pair']:.2f}x; reliability agrees on {100 * same / len(pg['pairs']):.1f} % of pairs")
PY
