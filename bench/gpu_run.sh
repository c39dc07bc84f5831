#!/usr/bin/env bash
# The offline geometry's prepared GPU run (issue 37): at most 10 minutes on one
# data-centre GPU, every result in one folder.
#
#   bash bench/gpu_run.sh OUT_DIR                    # on the GPU machine (DEVICE=cuda)
#   TINY=1 DEVICE=cpu bash bench/gpu_run.sh OUT_DIR  # the CPU dry run with tiny settings
#                                                    # (tests/offline_geometry/test_gpu_run.py)
#
# Stages, each with its own time cap so the whole fits in 10 minutes:
#   1. the registration model's surfels for frames 0-139 (SLIC, CPU, all cores), cached;
#   2. registration training, the shipped recipe (configs/shipped.toml) at 10x today's
#      steps (1 000 -> 10 000), capped at REG_MIN minutes of training;
#   3. FocDepthFormer training, the shipped recipe (configs/default.toml) at 10x today's
#      steps (1 070 -> 10 700), capped at FOC_MIN minutes;
#   4. the photometric SDF fits at the thesis's scale (triplane_sdf.THESIS_SCALE: 1 024
#      rays x 64 + 64 samples, a 256-wide decoder), wavelet-sdf and sdf, on the 6-view
#      bunny, SDF_ITERS steps each (the thesis's 100 000 do not fit in 10 minutes), with
#      their Chamfer scores (reconstruction/bench.learned_views), capped at SDF_CAP s.
# Each training stage writes its summary (steps reached, loss at the start and the end,
# time, device) into OUT_DIR/<stage>/train.json; OUT_DIR/results.json gathers them,
# OUT_DIR/device.txt says what ran it, OUT_DIR/run.log what happened when.
# Data: DATA (default ../shared/data) must hold rgbd_7scenes/.
set -euo pipefail

OUT=${1:?usage: bash bench/gpu_run.sh OUT_DIR}
PY=${PY:-python}
DEVICE=${DEVICE:-cuda}
DATA=${DATA:-$(cd "$(dirname "$0")/../.." && pwd)/shared/data}
mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
LOG="$OUT/run.log"
log() { echo "[$(date -u +%H:%M:%S)] $*" | tee -a "$LOG"; }

if [[ -n "${TINY:-}" ]]; then
  REG_STEPS=2 REG_MIN=1 FOC_STEPS=2 FOC_MIN=1 FRAMES=4 CAP=300 SDF_ITERS=2 SDF_CAP=300
  REG_EXTRA=$'train_frames = 4\nmesh_objects = 0\noverlap = [0.0, 1.0]'
  FOC_EXTRA=$'variants_per_frame = 0\nn_procedural = 4\nckpt_every = 1'
else
  REG_STEPS=10000 REG_MIN=2.5 FOC_STEPS=10700 FOC_MIN=2.5 FRAMES=140 CAP=200
  SDF_ITERS=${SDF_ITERS:-3000} SDF_CAP=200
  REG_EXTRA="" FOC_EXTRA=""
fi

{
  date -u
  command -v nvidia-smi >/dev/null && nvidia-smi || echo "no nvidia-smi"
  "$PY" -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda, 'available', torch.cuda.is_available())"
} > "$OUT/device.txt" 2>&1
"$PY" -c "from offline_geometry.common.device import pick_device; pick_device('$DEVICE')" \
  || { log "device $DEVICE refused"; exit 2; }
log "device $DEVICE, data $DATA, out $OUT${TINY:+ (tiny)}"

# 1. surfels (the registration's input), all cores
log "surfels for $FRAMES frames"
"$PY" - "$DATA/rgbd_7scenes" "$OUT/cache/surfels" "$FRAMES" <<'PYEOF' >> "$LOG" 2>&1
import sys
from multiprocessing import Pool
from pathlib import Path
from offline_geometry.registration import data as D
root, cache, n = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
def one(i):
    D.frame_surfels(root, i, 512, cache)
    return i
with Pool() as pool:
    done = pool.map(one, list(D.TRAIN_FRAMES)[:n])
print(f"{len(done)} frames cached in {cache}")
PYEOF

# 2. registration training
mkdir -p "$OUT/registration"
{ cat offline_geometry/registration/configs/shipped.toml
  printf 'steps = %s\ndata_root = "%s"\ncache_dir = "%s"\n%s\n' \
    "$REG_STEPS" "$DATA/rgbd_7scenes" "$OUT/cache/surfels" "$REG_EXTRA"; } \
  | grep -v '^steps = 700$' > "$OUT/registration/config.toml"
log "registration training: $REG_STEPS steps, at most $REG_MIN min"
timeout "$CAP" "$PY" -m offline_geometry.registration.train --out "$OUT/registration" \
  --config "$OUT/registration/config.toml" --device "$DEVICE" --minutes "$REG_MIN" \
  > "$OUT/registration/train.json" 2>> "$LOG" || log "registration training failed or hit its cap (rc $?)"

# 3. FocDepthFormer training
mkdir -p "$OUT/focal_depth"
{ grep -v -e '^minutes' -e '^steps' offline_geometry/focal_depth/configs/default.toml
  printf 'steps = %s\nminutes = 0.0\ndata_root = "%s"\ncache_dir = "%s"\n%s\n' \
    "$FOC_STEPS" "$DATA/rgbd_7scenes" "$OUT/cache/focal" "$FOC_EXTRA"; } \
  > "$OUT/focal_depth/config.toml"
log "FocDepthFormer training: $FOC_STEPS steps, at most $FOC_MIN min"
timeout "$CAP" "$PY" -m offline_geometry.focal_depth.train --out "$OUT/focal_depth" \
  --config "$OUT/focal_depth/config.toml" --device "$DEVICE" --minutes "$FOC_MIN" \
  > "$OUT/focal_depth/train.json" 2>> "$LOG" || log "FocDepthFormer training failed or hit its cap (rc $?)"

# 4. the photometric SDF fits at the thesis's scale, on the 6-view bunny
mkdir -p "$OUT/sdf"
log "SDF fits (thesis scale, photometric): $SDF_ITERS steps each, at most $SDF_CAP s"
timeout "$SDF_CAP" "$PY" - "$OUT/sdf" "$DEVICE" "$SDF_ITERS" "$DATA" <<'PYEOF' \
  > "$OUT/sdf/train.json" 2>> "$LOG" || log "SDF fits failed or hit their cap (rc $?)"
import json, os, sys
from pathlib import Path
import numpy as np
from offline_geometry.common.device import pick_device
from offline_geometry.reconstruction.bench import learned_views
from offline_geometry.common.io import read_obj
from offline_geometry.reconstruction.triplane_sdf import THESIS_SCALE
out, dev, iters, data = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3]), Path(sys.argv[4])
gt_v, gt_f = read_obj(data / "meshes" / "stanford_bunny.obj")
tau = float(np.ptp(gt_v, 0).max()) / 100.0
scale = {k: v for k, v in THESIS_SCALE.items() if k != "iters"}
hw, score_n = (240, 320), 200_000
if os.environ.get("TINY"):  # the dry run: the same code on a toy scale
    scale = dict(rays=64, n_samples=8, n_importance=8, hidden=32, mc_resolution=32)
    hw, score_n = (64, 80), 20_000  # the wavelet prior needs sides divisible by 2^3
res = learned_views(out, gt_v, gt_f, 6, hw, tau, iters, "photometric", scale, dev, score_n)
res["scale"] = scale
res["device"] = str(pick_device(dev))
res["steps"] = iters
print(json.dumps(res, default=str))
PYEOF

"$PY" - "$OUT" <<'PYEOF'
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
res = {"device": (out / "device.txt").read_text()}
for stage in ("registration", "focal_depth", "sdf"):
    f = out / stage / "train.json"
    txt = f.read_text().strip().splitlines() if f.exists() else []
    res[stage] = json.loads(txt[-1]) if txt else {"failed": "no summary (see run.log)"}
(out / "results.json").write_text(json.dumps(res, indent=1))
print(json.dumps({k: v for k, v in res.items() if k != "device"}, indent=1))
PYEOF
log "done: $OUT/results.json"
