#!/usr/bin/env python3
"""Checks the TensorRT engines of a depthgen bundle on its recorded test case.

Runs each engine once through trtexec (--loadInputs with the recorded float32 inputs,
--exportOutput to JSON) and compares its outputs with the outputs tract recorded at export.
Standard library only (JetPack's Python has no numpy guarantee). FP16 engines are compared
with FP16 tolerances: the grid within GRID_TOL_M metres, the features within a relative RMS
of FEATURE_REL_RMS.
"""
import argparse
import json
import math
import os
import struct
import subprocess
import sys
import tempfile

GRID_TOL_M = 0.05
FEATURE_REL_RMS = 0.02


def read_f32(path):
    with open(path, "rb") as f:
        data = f.read()
    return list(struct.unpack("<%df" % (len(data) // 4), data))


def run_engine(trtexec, engine, input_name, input_file, workdir):
    out = os.path.join(workdir, os.path.basename(engine) + ".json")
    cmd = [
        trtexec,
        "--loadEngine=" + engine,
        "--loadInputs=%s:%s" % (input_name, input_file),
        "--exportOutput=" + out,
        "--iterations=1",
        "--warmUp=0",
        "--duration=0",
    ]
    done = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    if done.returncode != 0:
        sys.stderr.write(done.stdout)
        raise SystemExit("check_engines.py: %s failed on %s" % (trtexec, engine))
    with open(out) as f:
        return {t["name"]: t["values"] for t in json.load(f)}


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--trtexec", default="trtexec")
    args = parser.parse_args()
    here = os.path.dirname(os.path.abspath(__file__))
    with open(os.path.join(here, "manifest.json")) as f:
        manifest = json.load(f)
    test = manifest["test"]
    ok = True
    with tempfile.TemporaryDirectory() as work:
        if manifest.get("encoder"):
            enc = manifest["encoder"]
            outs = run_engine(
                args.trtexec,
                os.path.join(here, "encoder.engine"),
                enc["inputs"][0]["name"],
                os.path.join(here, test["encoder_input"]),
                work,
            )
            got = outs[enc["outputs"][0]["name"]]
            want = read_f32(os.path.join(here, test["features"]))
            err = sum((a - b) ** 2 for a, b in zip(got, want))
            norm = sum(b * b for b in want) or 1.0
            rel = math.sqrt(err / norm)
            print("encoder.engine: features relative RMS error %.2e (limit %.0e)" % (rel, FEATURE_REL_RMS))
            ok &= len(got) == len(want) and rel <= FEATURE_REL_RMS
        dec = manifest["decoder"]
        outs = run_engine(
            args.trtexec,
            os.path.join(here, "decoder.engine"),
            dec["inputs"][0]["name"],
            os.path.join(here, test["decoder_input"]),
            work,
        )
        got = outs["grid"]
        want = test["expected_grid"]
        err = max(abs(a - b) for a, b in zip(got, want))
        print("decoder.engine: grid max error %.4f m (limit %.2f m)" % (err, GRID_TOL_M))
        ok &= len(got) == len(want) and err <= GRID_TOL_M
    if not ok:
        raise SystemExit("check_engines.py: an engine differs from the recorded outputs")
    print("check_engines.py: engines match the recorded test case")


if __name__ == "__main__":
    main()
