#!/usr/bin/env bash
# Runs one same-machine anchor (what a user would run instead of depthgen) in a Python venv kept
# outside the repository, installing its packages on first use. Prints the anchor's JSON line.
#   benches/anchors/run.sh render [H W [SEED:SEQ ...]]  MuJoCo's Python renderer on `gen --seed SEED`'s scenes (needs target/release/depthgen)
#   benches/anchors/run.sh decoder [VARIANT]  PyTorch training of the decoder (depthwise, vanilla or pool)
#   benches/anchors/run.sh encoder [HxW B] transformers' ViT-S/14 (PyTorch) on the CPU
#   benches/anchors/run.sh ort [HxW B]     the same model through onnxruntime
#   benches/anchors/run.sh rosbag BAG      PyPI rosbags reading and deserializing every message of BAG
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
venv="${DEPTHGEN_ANCHOR_VENV:-${XDG_CACHE_HOME:-$HOME/.cache}/depthgen-anchors}"
threads="${THREADS:-2}"
which="${1:-}"
shift || true

need() {
  [ -x "$venv/bin/python" ] || python3 -m venv "$venv"
  "$venv/bin/python" -c "import $1" 2>/dev/null || "$venv/bin/pip" install -q "${@:2}"
}

# torch's CPU-only wheels where its index is reachable, else PyPI's.
need_torch() {
  need torch torch --index-url https://download.pytorch.org/whl/cpu || need torch torch
}

case "$which" in
  render)
    need mujoco mujoco==3.17.0 numpy
    h="${1:-544}"; w="${2:-960}"
    shift 2 || shift $#
    bin="$repo/target/release/depthgen"
    [ -x "$bin" ] || { echo "build depthgen first: cargo build --release --bin depthgen" >&2; exit 2; }
    # The scenes `depthgen gen --bench` flew (SEED:SEQUENCE, from its `anchor` field), else 0:0.
    worlds=("$@"); [ ${#worlds[@]} -gt 0 ] || worlds=("0:0")
    tmp="$(mktemp -d)"; trap 'rm -rf "$tmp"' EXIT
    for world in "${worlds[@]}"; do
      seed="${world%%:*}"; sequence="${world#*:}"
      "$bin" world --seed "$seed" --sequence "${sequence:-0}" --with-drone --out "$tmp/w.xml" >/dev/null
      "$venv/bin/python" "$here/mujoco_render_bench.py" "$tmp/w.xml" "$h" "$w" 120 >>"$tmp/runs.jsonl"
    done
    # One line over all worlds: frames / total time.
    "$venv/bin/python" - "$tmp/runs.jsonl" "${worlds[*]}" <<'PY'
import json, sys
runs = [json.loads(l) for l in open(sys.argv[1])]
frames = sum(r["frames"] for r in runs)
seconds = sum(r["frames"] / r["frames_per_s"] for r in runs)
cpu = sum(r["frames"] * r["cpu_ms_per_frame"] * 1e-3 for r in runs)
print(json.dumps({"anchor": "mujoco-python", "mujoco": runs[0]["mujoco"], "resolution": runs[0]["resolution"],
                  "worlds": sys.argv[2].split(), "frames": frames, "frames_per_s": frames / seconds,
                  "per_world_frames_per_s": [round(r["frames_per_s"], 1) for r in runs],
                  "cpu_ms_per_frame": cpu / frames * 1e3, "cores_busy": cpu / seconds}))
PY
    ;;
  decoder)
    need_torch
    "$venv/bin/python" "$here/torch_decoder_bench.py" "$threads" "${1:-depthwise}"
    ;;
  encoder)
    need_torch
    need transformers transformers
    "$venv/bin/python" "$here/torch_encoder_bench.py" "${1:-266x476}" "${2:-4}" "$threads"
    ;;
  ort)
    need_torch
    need onnxruntime transformers onnx onnxruntime
    "$venv/bin/python" "$here/ort_encoder_bench.py" "${1:-266x476}" "${2:-4}" "$threads"
    ;;
  rosbag)
    need rosbags rosbags==0.11.9 numpy
    [ -n "${1:-}" ] || { echo "usage: run.sh rosbag BAG (depthgen bench --only rosbag --rosbag-keep DIR writes one)" >&2; exit 2; }
    "$venv/bin/python" "$here/rosbags_read_bench.py" "$1"
    ;;
  *)
    sed -n '2,9p' "$0" >&2
    exit 2
    ;;
esac
