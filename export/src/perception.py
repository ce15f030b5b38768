#!/usr/bin/env python3
"""depthgen perception on the drone: frames -> encoder engine -> ring of the last H feature maps
-> decoder engine -> the 4 x 7 grid, sent to cfmpc as GRID messages (deploy/PROTOCOL.md).

Runtimes behind one interface: TensorRT engines (JetPack's `tensorrt` Python package; device
memory through pycuda: `pip3 install pycuda`), or onnxruntime on the ONNX files (for testing on
any machine). Frames from a folder of PNGs (sorted by name; no extra package needed) or a camera
(`--camera 0` or a GStreamer pipeline, through JetPack's OpenCV).

The camera pose of each frame must come from the state estimate: `--poses FILE` gives one line
per frame, `name px py pz qw qx qy qz` (camera position in the world, world_from_camera in the
optical frame); without it every grid carries `--static-pose` (default: at the origin, looking
along world x with z up).

Examples:
    python3 perception.py --runtime tensorrt --camera 0 --cfmpc 127.0.0.1:47800
    python3 perception.py --runtime onnxruntime --frames frames/ --print > grids.jsonl
"""
import argparse
import json
import os
import socket
import struct
import sys
import time
import zlib

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))


# ---------------------------------------------------------------- runtimes (one interface)
class OnnxRuntime:
    """Runs an ONNX file with onnxruntime (CPU)."""

    def __init__(self, path):
        import onnxruntime as ort

        self.session = ort.InferenceSession(path, providers=["CPUExecutionProvider"])

    def run(self, inputs):
        names = [o.name for o in self.session.get_outputs()]
        return dict(zip(names, self.session.run(None, inputs)))


class TensorRTRuntime:
    """Runs a serialised TensorRT engine (TensorRT 8.5 bindings API) with pycuda buffers."""

    def __init__(self, path):
        import pycuda.autoinit  # noqa: F401  (creates the CUDA context)
        import pycuda.driver as cuda
        import tensorrt as trt

        self.cuda = cuda
        logger = trt.Logger(trt.Logger.WARNING)
        with open(path, "rb") as f:
            self.engine = trt.Runtime(logger).deserialize_cuda_engine(f.read())
        if self.engine is None:
            raise SystemExit("perception.py: cannot load %s (built for another device or TensorRT?)" % path)
        self.context = self.engine.create_execution_context()
        self.buffers = {}
        for i in range(self.engine.num_bindings):
            name = self.engine.get_binding_name(i)
            shape = tuple(self.engine.get_binding_shape(i))
            host = np.empty(shape, dtype=np.float32)
            self.buffers[name] = (i, host, cuda.mem_alloc(host.nbytes), self.engine.binding_is_input(i))

    def run(self, inputs):
        bindings = [0] * len(self.buffers)
        for name, (i, host, dev, is_input) in self.buffers.items():
            bindings[i] = int(dev)
            if is_input:
                self.cuda.memcpy_htod(dev, np.ascontiguousarray(inputs[name], dtype=np.float32))
        self.context.execute_v2(bindings)
        out = {}
        for name, (i, host, dev, is_input) in self.buffers.items():
            if not is_input:
                self.cuda.memcpy_dtoh(host, dev)
                out[name] = host.copy()
        return out


# ---------------------------------------------------------------- frames
def read_png_rgb(path):
    """8-bit RGB or RGBA PNG (non-interlaced) as an (H, W, 3) uint8 array."""
    with open(path, "rb") as f:
        data = f.read()
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise SystemExit("perception.py: %s is not a PNG" % path)
    pos, idat, width, height, ctype = 8, b"", 0, 0, 0
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        kind = data[pos + 4 : pos + 8]
        body = data[pos + 8 : pos + 8 + length]
        if kind == b"IHDR":
            width, height, depth, ctype, _, _, interlace = struct.unpack(">IIBBBBB", body)
            if depth != 8 or ctype not in (2, 6) or interlace:
                raise SystemExit("perception.py: %s: only 8-bit RGB/RGBA non-interlaced PNGs" % path)
        elif kind == b"IDAT":
            idat += body
        pos += 12 + length
    bpp = 3 if ctype == 2 else 4
    raw = zlib.decompress(idat)
    stride = width * bpp
    out = np.zeros((height, stride), dtype=np.uint8)
    prev = np.zeros(stride, dtype=np.int32)
    for y in range(height):
        ftype = raw[y * (stride + 1)]
        line = np.frombuffer(raw, dtype=np.uint8, count=stride, offset=y * (stride + 1) + 1).astype(np.int32)
        if ftype == 0:
            cur = line
        elif ftype == 2:
            cur = (line + prev) & 255
        else:
            cur = np.zeros(stride, dtype=np.int32)
            for x in range(stride):
                a = cur[x - bpp] if x >= bpp else 0
                b = prev[x]
                c = prev[x - bpp] if x >= bpp else 0
                if ftype == 1:
                    p = a
                elif ftype == 3:
                    p = (a + b) // 2
                else:
                    pa, pb, pc = abs(b - c), abs(a - c), abs(a + b - 2 * c)
                    p = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
                cur[x] = (line[x] + p) & 255
        out[y] = cur
        prev = cur
    return out.reshape(height, width, bpp)[:, :, :3]


def folder_frames(folder):
    names = sorted(n for n in os.listdir(folder) if n.lower().endswith(".png"))
    if not names:
        raise SystemExit("perception.py: no PNG files in %s" % folder)
    for n in names:
        yield n, read_png_rgb(os.path.join(folder, n))


def camera_frames(source):
    import cv2

    cap = cv2.VideoCapture(int(source) if source.isdigit() else source)
    if not cap.isOpened():
        raise SystemExit("perception.py: cannot open camera %s" % source)
    i = 0
    while True:
        ok, bgr = cap.read()
        if not ok:
            return
        yield "frame-%06d" % i, bgr[:, :, ::-1]
        i += 1


# ---------------------------------------------------------------- preprocessing
def area_matrix(n_in, n_out):
    """Area-average weights (n_out, n_in), as the scratch baseline's training resize."""
    scale = n_in / n_out
    m = np.zeros((n_out, n_in))
    for o in range(n_out):
        a, b = o * scale, (o + 1) * scale
        i = int(np.floor(a))
        while i < b and i < n_in:
            lo, hi = max(a, i), min(b, i + 1)
            if hi > lo:
                m[o, i] = (hi - lo) / scale
            i += 1
    return m


class Perception:
    def __init__(self, bundle, runtime):
        with open(os.path.join(bundle, "manifest.json")) as f:
            self.m = json.load(f)
        m = self.m
        self.history, self.stride = max(1, m["history"]), max(1, m["stride"])
        make = {"onnxruntime": lambda name: OnnxRuntime(os.path.join(bundle, name + ".onnx")),
                "tensorrt": lambda name: TensorRTRuntime(os.path.join(bundle, name + ".engine"))}[runtime]
        self.encoder = make("encoder") if m.get("encoder") else None
        self.decoder = make("decoder")
        self.mean = np.array(m["preprocessing"]["mean"], dtype=np.float32).reshape(3, 1, 1)
        self.std = np.array(m["preprocessing"]["std"], dtype=np.float32).reshape(3, 1, 1)
        self.ring = []
        self.area = None

    def entry(self, rgb):
        m = self.m
        if self.encoder is None:
            ih, iw = m["preprocessing"]["input_hw"]
            if self.area is None:
                self.area = (area_matrix(rgb.shape[0], ih), area_matrix(rgb.shape[1], iw))
            ry, rx = self.area
            planes = [np.floor(ry @ rgb[:, :, c].astype(np.float64) @ rx.T + 0.5) for c in range(3)]
            x = np.clip(np.stack(planes), 0, 255).astype(np.float32) / 255.0
            return (x - self.mean) / self.std
        binding = m["encoder"]["inputs"][0]
        shape = binding["shape"]
        if shape[-1] != 3:
            raise SystemExit("perception.py: export the encoder with --encoder-input camera")
        x = rgb.astype(np.float32).reshape(shape)
        out = self.encoder.run({binding["name"]: x})
        return out[m["encoder"]["outputs"][0]["name"]][0]

    def grid(self, rgb):
        e = self.entry(rgb)
        span = (self.history - 1) * self.stride + 1
        if not self.ring:
            self.ring = [e] * span
        else:
            self.ring = (self.ring + [e])[-span:]
        x = np.stack([self.ring[j * self.stride] for j in range(self.history)]).astype(np.float32)
        binding = self.m["decoder"]["inputs"][0]
        out = self.decoder.run({binding["name"]: x.reshape(binding["shape"])})
        return out["grid"].reshape(-1)


# ---------------------------------------------------------------- protocol
def grid_datagram(seq, stamp_ns, pose, grid, rows, cols):
    head = b"CFMP" + struct.pack("<HHIIQ", 1, 2, seq, 0, stamp_ns)
    body = struct.pack("<7d", *pose) + struct.pack("<HHI", rows, cols, 0)
    return head + body + struct.pack("<%df" % len(grid), *grid)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bundle", default=HERE)
    p.add_argument("--runtime", choices=["tensorrt", "onnxruntime"], default="tensorrt")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--frames", help="folder of PNG frames")
    src.add_argument("--camera", help="camera index or GStreamer pipeline (OpenCV)")
    p.add_argument("--cfmpc", help="HOST:PORT of cfmpc to send GRID messages to")
    p.add_argument("--print", action="store_true", help="print one JSON line per frame")
    p.add_argument("--poses", help="per-frame camera poses: name px py pz qw qx qy qz")
    p.add_argument("--static-pose", default="0,0,0,0.5,-0.5,0.5,-0.5",
                   help="px,py,pz,qw,qx,qy,qz when no --poses (default: origin, optical z along world x)")
    args = p.parse_args()
    perception = Perception(args.bundle, args.runtime)
    poses = {}
    if args.poses:
        with open(args.poses) as f:
            for line in f:
                parts = line.split()
                if len(parts) == 8:
                    poses[parts[0]] = [float(v) for v in parts[1:]]
    static = [float(v) for v in args.static_pose.split(",")]
    sock, addr = None, None
    if args.cfmpc:
        host, port = args.cfmpc.rsplit(":", 1)
        addr = (host, int(port))
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rows, cols = perception.m["grid"]
    frames = folder_frames(args.frames) if args.frames else camera_frames(args.camera)
    for seq, (name, rgb) in enumerate(frames, start=1):
        stamp = time.monotonic_ns()
        t0 = time.perf_counter()
        grid = perception.grid(rgb)
        ms = (time.perf_counter() - t0) * 1e3
        if sock is not None:
            pose = poses.get(name, static)
            sock.sendto(grid_datagram(seq, stamp, pose, [float(g) for g in grid], rows, cols), addr)
        if args.print:
            try:
                print(json.dumps({"frame": name, "grid": [float(g) for g in grid], "ms": round(ms, 3)}))
            except BrokenPipeError:
                return
    sys.stdout.flush()


if __name__ == "__main__":
    main()
