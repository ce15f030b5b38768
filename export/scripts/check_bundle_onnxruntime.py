#!/usr/bin/env python3
"""Checks a depthgen bundle's ONNX files with the ONNX project's own tools.

onnx.checker (full check, with shape inference) on encoder.onnx and decoder.onnx; then
onnxruntime (CPU) runs both on the bundle's test case and compares with the outputs tract
recorded at export (features and grid), and times them. Prints one JSON line.

Not needed by `cargo test`. Setup (a venv outside the repository):
    python3 -m venv ~/ortenv && ~/ortenv/bin/pip install onnx onnxruntime numpy
    ~/ortenv/bin/python export/scripts/check_bundle_onnxruntime.py BUNDLE [--repeats 5]
"""
import argparse
import json
import os
import statistics
import sys
import time

import numpy as np
import onnx
import onnxruntime as ort


def load_f32(path, shape):
    data = np.fromfile(path, dtype="<f4")
    return data.reshape(shape)


def timed(session, feeds, repeats):
    outs = session.run(None, feeds)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        session.run(None, feeds)
        times.append(time.perf_counter() - t0)
    return outs, statistics.median(times) * 1e3


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("bundle")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    with open(os.path.join(args.bundle, "manifest.json")) as f:
        manifest = json.load(f)
    test = manifest["test"]
    report = {"onnx": onnx.__version__, "onnxruntime": ort.__version__}
    ok = True
    opts = ort.SessionOptions()
    for key in ("encoder", "decoder"):
        info = manifest.get(key)
        if not info:
            continue
        path = os.path.join(args.bundle, info["file"])
        model = onnx.load(path)
        onnx.checker.check_model(model, full_check=True)
        opset = [o.version for o in model.opset_import if o.domain in ("", "ai.onnx")]
        ops = sorted({n.op_type for n in model.graph.node})
        report[key] = {"checker": "ok", "opset": opset, "ops_match_manifest": ops == info["op_types"]}
        ok &= ops == info["op_types"] and opset == [info["opset"]]
        session = ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])
        binding = info["inputs"][0]
        if key == "encoder":
            x = load_f32(os.path.join(args.bundle, test["encoder_input"]), binding["shape"])
            outs, ms = timed(session, {binding["name"]: x}, args.repeats)
            want = load_f32(os.path.join(args.bundle, test["features"]), info["outputs"][0]["shape"])
            err = float(np.abs(outs[0] - want).max())
            report[key].update({"max_abs_error_vs_tract": err, "median_ms": ms})
            ok &= err <= 1e-4
        else:
            x = load_f32(os.path.join(args.bundle, test["decoder_input"]), binding["shape"])
            outs, ms = timed(session, {binding["name"]: x}, args.repeats)
            names = [o["name"] for o in info["outputs"]]
            grid = outs[names.index("grid")].reshape(-1)
            err = float(np.abs(grid - np.array(test["expected_grid"], dtype=np.float32)).max())
            report[key].update({"grid_max_error_vs_tract_m": err, "median_ms": ms})
            ok &= err <= 1e-4
    report["ok"] = bool(ok)
    print(json.dumps(report))
    if not ok:
        sys.exit(1)


if __name__ == "__main__":
    main()
