#!/usr/bin/env python3
"""depthgen perception on the drone: frames -> encoder engine -> ring of the last H feature maps
-> decoder engine -> the 4 x 7 grid, sent to cfmpc as GRID messages (deploy/PROTOCOL.md).

Runtimes behind one interface: TensorRT engines (JetPack's `tensorrt` Python package; device
memory through pycuda: `pip3 install pycuda`), or onnxruntime on the ONNX files (for testing on
any machine). Frames from a folder of PNGs (sorted by name; no extra package needed) or a camera
(`--camera 0` or a GStreamer pipeline, through JetPack's OpenCV).

The camera pose of each frame must come from the state estimate: `--px4-odometry` takes it from
PX4's odometry over DDS at the frame's time (Cyclone DDS: `pip3 install cyclonedds`) with the
bundle's camera mount; `--poses FILE` gives one line per frame, `name px py pz qw qx qy qz`
(camera position in the world, world_from_camera in the optical frame); without either every
grid carries `--static-pose` (default: at the origin, looking along world x with z up). Frames
may also come from a ROS 2 sensor_msgs/Image topic (`--ros-image`), and `--grid-topic` publishes
each grid as a 7x4 32FC1 image for Foxglove or rqt.

Examples:
    python3 perception.py --runtime tensorrt --camera 0 --cfmpc 127.0.0.1:47800
    python3 perception.py --runtime onnxruntime --frames frames/ --print > grids.jsonl
    python3 perception.py --runtime tensorrt --ros-image /camera/image_raw --px4-odometry \
        --cfmpc 127.0.0.1:47800 --grid-topic /depthgen/grid    # with cfmpc --px4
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

# Stamps are judged against this computer's clock (ROS time: the system clock), as cfmpc --px4
# judges PX4's (its px4.stamp_ahead_s): further ahead is a corrupted stamp or a wrong clock.
STAMP_AHEAD_NS = 50_000_000
# Odometry older than this on arrival cannot place a frame that is still fresh.
ODOMETRY_MAX_AGE_NS = 500_000_000
# A frame older than this on arrival would give cfmpc a grid of the past.
FRAME_MAX_AGE_NS = 1_000_000_000


class Skips:
    """Frames and samples not used, counted by reason; the first ten of a reason are printed as
    they happen, every count at exit."""

    def __init__(self):
        self.counts = {}

    def skip(self, what, reason, detail):
        key = "%s: %s" % (what, reason)
        self.counts[key] = self.counts.get(key, 0) + 1
        if self.counts[key] <= 10:
            sys.stderr.write("perception.py: %s refused: %s\n" % (what, detail))

    def report(self):
        if self.counts:
            sys.stderr.write("perception.py: skipped %s\n" % json.dumps(self.counts, sort_keys=True))


SKIPS = Skips()


def stamp_problem(stamp_ns, now_ns, max_age_ns):
    """None for a stamp within the window around `now_ns`, else (reason, detail)."""
    ahead = stamp_ns - now_ns
    if ahead > STAMP_AHEAD_NS:
        return "stamp ahead of the clock", "stamped %.3f s ahead of this computer's clock (more than %.3f s)" % (
            ahead * 1e-9, STAMP_AHEAD_NS * 1e-9)
    if -ahead > max_age_ns:
        return "stamp too old", "stamped %.3f s ago (more than %.3f s)" % (-ahead * 1e-9, max_age_ns * 1e-9)
    return None


def header_stamp_ns(stamp):
    """A builtin_interfaces/Time as ns, or (None, reason, detail) for one no clock can read."""
    sec, nanosec = int(stamp.sec), int(stamp.nanosec)
    if sec < 0 or not 0 <= nanosec < 1_000_000_000:
        return None, "bad header stamp", "header stamp %d s %d ns (expected sec >= 0, 0 <= nanosec < 1e9)" % (
            sec, nanosec)
    return sec * 1_000_000_000 + nanosec, None, None


# ---------------------------------------------------------------- runtimes (one interface)
class OnnxRuntime:
    """Runs an ONNX file with onnxruntime (CPU)."""

    def __init__(self, path):
        try:
            import onnxruntime as ort
        except ImportError:
            raise SystemExit("perception.py: --runtime onnxruntime needs onnxruntime (pip3 install onnxruntime)")
        if not os.path.isfile(path):
            raise SystemExit("perception.py: %s: no such file (is --bundle a bundle?)" % path)
        try:
            self.session = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types
            raise SystemExit("perception.py: %s: onnxruntime cannot load it: %s" % (path, str(e).splitlines()[0]))

    def run(self, inputs):
        names = [o.name for o in self.session.get_outputs()]
        return dict(zip(names, self.session.run(None, inputs)))


class TensorRTRuntime:
    """Runs a serialised TensorRT engine (TensorRT 8.5 bindings API) with pycuda buffers."""

    def __init__(self, path):
        try:
            import pycuda.autoinit  # noqa: F401  (creates the CUDA context)
            import pycuda.driver as cuda
            import tensorrt as trt
        except ImportError as e:
            raise SystemExit("perception.py: --runtime tensorrt needs TensorRT and pycuda (JetPack's python3-libnvinfer, "
                             "pip3 install pycuda): %s; elsewhere use --runtime onnxruntime" % e)
        if not os.path.isfile(path):
            raise SystemExit("perception.py: %s: no such file (run ./build_engines.sh in the bundle first)" % path)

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
class FrameError(Exception):
    """A frame that cannot be used: skipped and counted, never a traceback."""

    def __init__(self, reason, detail):
        super().__init__(detail)
        self.reason, self.detail = reason, detail


# Largest PNG side read: the inflated size is bounded by the declared one, and this bounds that.
MAX_PNG_SIDE = 8192


def png_chunks(data, path):
    """(kind, body) of each chunk, lengths checked against the file."""
    pos = 8
    while pos < len(data):
        if pos + 12 > len(data):
            raise FrameError("truncated PNG", "%s: truncated chunk header at byte %d" % (path, pos))
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        if pos + 12 + length > len(data):
            raise FrameError("truncated PNG", "%s: chunk at byte %d declares %d bytes, %d left" % (
                path, pos, length, len(data) - pos - 12))
        yield data[pos + 4 : pos + 8], data[pos + 8 : pos + 8 + length]
        pos += 12 + length


def png_header(kind, body, path):
    """(width, height, bytes per pixel) from the first chunk, which must be a valid IHDR."""
    if kind != b"IHDR" or len(body) != 13:
        raise FrameError("no PNG header", "%s: the first chunk is not a 13-byte IHDR" % path)
    width, height, depth, ctype, _, _, interlace = struct.unpack(">IIBBBBB", body)
    if not (1 <= width <= MAX_PNG_SIDE and 1 <= height <= MAX_PNG_SIDE):
        raise FrameError("PNG size", "%s: %dx%d (expected sides 1..%d)" % (path, width, height, MAX_PNG_SIDE))
    if depth != 8 or ctype not in (2, 6) or interlace:
        raise FrameError("PNG format", "%s: only 8-bit RGB/RGBA non-interlaced PNGs" % path)
    return width, height, 3 if ctype == 2 else 4


def inflate_bounded(idat, size, path):
    """The image data inflated to exactly `size` bytes; more (a zlib bomb) or less is an error."""
    z = zlib.decompressobj()
    try:
        raw = z.decompress(idat, size + 1)
    except zlib.error as e:
        raise FrameError("PNG data", "%s: %s" % (path, e))
    if len(raw) != size:
        why = "inflates beyond" if len(raw) > size else "inflates to %d bytes, short of" % len(raw)
        raise FrameError("PNG data", "%s: image data %s its declared %d bytes" % (path, why, size))
    return raw


def read_png_rgb(path):
    """8-bit RGB or RGBA PNG (non-interlaced) as an (H, W, 3) uint8 array; FrameError for a file
    that is not one (the declared size bounds what is inflated)."""
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_PNG_SIDE * MAX_PNG_SIDE * 4 + (1 << 20))
    except OSError as e:
        raise FrameError("unreadable", "%s: %s" % (path, e.strerror or e))
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise FrameError("not a PNG", "%s is not a PNG" % path)
    chunks = png_chunks(data, path)
    first = next(chunks, (b"", b""))
    width, height, bpp = png_header(first[0], first[1], path)
    idat = b"".join(body for kind, body in chunks if kind == b"IDAT")
    stride = width * bpp
    raw = inflate_bounded(idat, height * (stride + 1), path)
    return unfilter(raw, width, height, bpp, path)


def unfilter(raw, width, height, bpp, path):
    """PNG's per-row filters undone: (H, W, 3) uint8."""
    stride = width * bpp
    out = np.zeros((height, stride), dtype=np.uint8)
    prev = np.zeros(stride, dtype=np.int32)
    for y in range(height):
        ftype = raw[y * (stride + 1)]
        if ftype > 4:
            raise FrameError("PNG data", "%s: row %d has filter type %d (expected 0..4)" % (path, y, ftype))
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
    """(name, rgb) of each PNG in `folder`, sorted by name; a PNG that cannot be read is skipped
    and counted."""
    try:
        names = sorted(n for n in os.listdir(folder) if n.lower().endswith(".png"))
    except OSError as e:
        raise SystemExit("perception.py: --frames %s: %s" % (folder, e.strerror or e))
    if not names:
        raise SystemExit("perception.py: --frames %s: no PNG files" % folder)
    for n in names:
        try:
            yield n, read_png_rgb(os.path.join(folder, n))
        except FrameError as e:
            SKIPS.skip("frame", e.reason, e.detail)


def camera_frames(source, camera_hz=None):
    """Frames of an OpenCV camera; with the bundle's `camera_hz` (a run whose history is a
    spacing in seconds) the camera is set to that rate and refused at another."""
    try:
        import cv2
    except ImportError:
        raise SystemExit("perception.py: --camera needs OpenCV (JetPack's python3-opencv, or pip3 install opencv-python)")

    cap = cv2.VideoCapture(int(source) if source.isdigit() else source)
    if not cap.isOpened():
        raise SystemExit("perception.py: cannot open camera %s" % source)
    if camera_hz:
        cap.set(cv2.CAP_PROP_FPS, camera_hz)
        reported = cap.get(cv2.CAP_PROP_FPS)
        if reported > 0 and abs(reported - camera_hz) > 0.05 * camera_hz:
            raise SystemExit("perception.py: camera %s runs at %.1f Hz; the bundle's history stride is for "
                             "camera_hz %.1f (export the run again with --camera-hz %.1f)"
                             % (source, reported, camera_hz, reported))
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


def load_manifest(bundle):
    """The bundle's manifest.json with the keys perception.py reads checked: SystemExit naming
    the file and the key otherwise."""
    path = os.path.join(bundle, "manifest.json")
    try:
        with open(path, "rb") as f:
            m = json.loads(f.read(16 << 20))
    except OSError as e:
        raise SystemExit("perception.py: %s: %s (is --bundle a bundle folder?)" % (path, e.strerror or e))
    except ValueError as e:
        raise SystemExit("perception.py: %s: not JSON: %s" % (path, e))

    def need(cond, key, expected):
        if not cond:
            raise SystemExit("perception.py: %s: %s: expected %s" % (path, key, expected))

    need(isinstance(m, dict), "the top level", "an object")
    for key in ("history", "stride"):
        need(isinstance(m.get(key), int) and 1 <= m[key] <= 64, key, "an integer 1..64")
    hz = m.get("camera_hz")
    need(hz is None or (isinstance(hz, (int, float)) and not isinstance(hz, bool) and 0 < hz <= 1000),
         "camera_hz", "a rate in (0, 1000] Hz")
    grid = m.get("grid")
    need(isinstance(grid, list) and len(grid) == 2 and all(isinstance(v, int) and 1 <= v <= 64 for v in grid),
         "grid", "[rows, cols]")
    cam = m.get("camera")
    need(isinstance(cam, dict) and all(isinstance(cam.get(k), int) and 1 <= cam[k] <= MAX_PNG_SIDE
                                       for k in ("width", "height")), "camera.width/height", "pixels 1..8192")
    pre = m.get("preprocessing")
    need(isinstance(pre, dict) and all(isinstance(pre.get(k), list) and len(pre[k]) == 3 for k in ("mean", "std")),
         "preprocessing.mean/std", "3 numbers each")
    for graph in ("decoder", "encoder") if m.get("encoder") else ("decoder",):
        g = m.get(graph)
        ok = isinstance(g, dict) and all(
            isinstance(g.get(k), list) and g[k] and isinstance(g[k][0], dict) and isinstance(g[k][0].get("name"), str)
            for k in ("inputs", "outputs"))
        ok = ok and isinstance(g["inputs"][0].get("shape"), list) and all(
            isinstance(d, int) and 1 <= d <= 1 << 16 for d in g["inputs"][0]["shape"])
        need(ok, graph + ".inputs/outputs", "[{name, shape}] as export writes them")
    if not m.get("encoder"):
        hw = pre.get("input_hw")
        need(isinstance(hw, list) and len(hw) == 2 and all(isinstance(v, int) and 1 <= v <= MAX_PNG_SIDE for v in hw),
             "preprocessing.input_hw", "[height, width]")
    return m


class Perception:
    def __init__(self, bundle, runtime):
        self.m = load_manifest(bundle)
        m = self.m
        self.history, self.stride = m["history"], m["stride"]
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
        """The grid for one frame; FrameError for a frame of another size than the bundle's
        camera (refused, not resized: the intrinsics describe the camera's own size)."""
        cam = self.m["camera"]
        if rgb.shape[:2] != (cam["height"], cam["width"]):
            raise FrameError("size", "%dx%d frame (the bundle's camera is %dx%d)" % (
                rgb.shape[1], rgb.shape[0], cam["width"], cam["height"]))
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


# ---------------------------------------------------------------- ROS 2 over DDS (PX4 flights)
# Cyclone DDS (`pip3 install cyclonedds`) speaks ROS 2's wire conventions without a ROS
# installation: topic "rt" + name, type "<pkg>::msg::dds_::<Msg>_", plain CDR.
def ros2_types():
    """The ROS 2 message types perception.py reads and writes, as Cyclone IDL structs."""
    from dataclasses import dataclass

    import cyclonedds.idl.types as t
    from cyclonedds.idl import IdlStruct

    @dataclass
    class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
        sec: t.int32
        nanosec: t.uint32

    @dataclass
    class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
        stamp: Time
        frame_id: str

    @dataclass
    class Image(IdlStruct, typename="sensor_msgs::msg::dds_::Image_"):
        header: Header
        height: t.uint32
        width: t.uint32
        encoding: str
        is_bigendian: t.uint8
        step: t.uint32
        data: t.sequence[t.uint8]

    @dataclass
    class VehicleOdometry(IdlStruct, typename="px4_msgs::msg::dds_::VehicleOdometry_"):
        timestamp: t.uint64
        timestamp_sample: t.uint64
        pose_frame: t.uint8
        position: t.array[t.float32, 3]
        q: t.array[t.float32, 4]
        velocity_frame: t.uint8
        velocity: t.array[t.float32, 3]
        angular_velocity: t.array[t.float32, 3]
        position_variance: t.array[t.float32, 3]
        orientation_variance: t.array[t.float32, 3]
        velocity_variance: t.array[t.float32, 3]
        reset_counter: t.uint8
        quality: t.int8

    return {"Time": Time, "Header": Header, "Image": Image, "VehicleOdometry": VehicleOdometry}


def ros_name_ok(name):
    """An absolute ROS 2 name: /-separated tokens of letters, digits and _, none starting with a
    digit (ROS 2's name rules)."""
    tokens = name.split("/")
    return (name.startswith("/") and len(name) <= 255 and len(tokens) > 1 and all(
        t and (t[0].isalpha() or t[0] == "_") and all(c.isascii() and (c.isalnum() or c == "_") for c in t)
        for t in tokens[1:]))


def ros_topic(name):
    """A ROS 2 topic name as its DDS topic name."""
    if not ros_name_ok(name):
        raise SystemExit("perception.py: topic %r: expected an absolute ROS 2 name like /camera/image_raw" % name)
    return "rt" + name


IMAGE_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}
MAX_IMAGE_PIXELS = 32 * 1024 * 1024


def image_rgb(msg):
    """An RGB (H, W, 3) uint8 array from a sensor_msgs/Image, checked before use; None (with the
    reason) for what cannot be a camera frame."""
    channels = IMAGE_CHANNELS.get(msg.encoding)
    if channels is None:
        return None, "encoding %r (expected one of %s)" % (msg.encoding, ", ".join(IMAGE_CHANNELS))
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h == 0 or w == 0 or h * w > MAX_IMAGE_PIXELS:
        return None, "size %dx%d (expected 1..%d pixels)" % (w, h, MAX_IMAGE_PIXELS)
    if step < w * channels or len(msg.data) < step * h:
        return None, "step %d / %d bytes for %dx%d %s" % (step, len(msg.data), w, h, msg.encoding)
    rows = np.frombuffer(bytes(msg.data[: step * h]), dtype=np.uint8).reshape(h, step)
    px = rows[:, : w * channels].reshape(h, w, channels)
    if channels == 1:
        return np.repeat(px, 3, axis=2), None
    rgb = px[:, :, :3]
    return (rgb[:, :, ::-1] if msg.encoding.startswith("bgr") else rgb).copy(), None


class Ros2:
    """One DDS participant on ROS_DOMAIN_ID for every topic perception.py uses."""

    def __init__(self):
        from cyclonedds.domain import DomainParticipant

        domain = os.environ.get("ROS_DOMAIN_ID", "").strip() or "0"
        if not domain.isdigit() or int(domain) > 232:
            raise SystemExit("perception.py: ROS_DOMAIN_ID %r: expected 0..232" % domain)
        self.participant = DomainParticipant(int(domain))
        self.types = ros2_types()

    def reader(self, name, cls, depth):
        from cyclonedds.core import Policy, Qos
        from cyclonedds.sub import DataReader
        from cyclonedds.topic import Topic

        qos = Qos(Policy.Reliability.BestEffort, Policy.Durability.Volatile, Policy.History.KeepLast(depth))
        return DataReader(self.participant, Topic(self.participant, ros_topic(name), cls), qos=qos)

    def writer(self, name, cls):
        from cyclonedds.core import Policy, Qos
        from cyclonedds.pub import DataWriter
        from cyclonedds.topic import Topic

        qos = Qos(Policy.Reliability.Reliable(0), Policy.Durability.Volatile, Policy.History.KeepLast(1))
        return DataWriter(self.participant, Topic(self.participant, ros_topic(name), cls), qos=qos)


def ros2_frames(ros, topic, idle_s=None, now_ns=time.time_ns):  # now_ns None: a replay
    """Frames of a sensor_msgs/Image topic: (name, rgb, stamp_ns from the header). Frames that
    cannot be decoded, or whose header stamp is not a time within the window around `now_ns`
    (ROS time), are skipped and counted; ends after `idle_s` without a frame. The reader exists
    from this call on (not from the first frame asked for)."""
    reader = ros.reader(topic, ros.types["Image"], 2)

    def frames():
        last, seq = time.monotonic(), 0
        while True:
            samples = reader.take(N=4)
            if not samples:
                if idle_s is not None and time.monotonic() - last > idle_s:
                    return
                time.sleep(0.002)
                continue
            last = time.monotonic()
            # Every frame is checked (a refusal says why); only the newest good one runs: the
            # perception must not fall behind the camera.
            newest = None
            for msg in samples:
                stamp_ns, reason, detail = header_stamp_ns(msg.header.stamp)
                problem = (reason, detail) if stamp_ns is None else (
                    None if now_ns is None else stamp_problem(stamp_ns, now_ns(), FRAME_MAX_AGE_NS))
                rgb, why = image_rgb(msg) if problem is None else (None, None)
                if problem is not None:
                    SKIPS.skip("%s frame" % topic, problem[0], problem[1])
                elif rgb is None:
                    SKIPS.skip("%s frame" % topic, why.split(" ")[0], why)
                else:
                    newest = (stamp_ns, rgb)
            if newest is None:
                continue
            stamp_ns, rgb = newest
            yield "%s-%06d" % (topic.strip("/").replace("/", "_"), seq), rgb, stamp_ns
            seq += 1

    return frames()


# The camera's optical frame (x right, y down, z forward) in the FLU body: world_from_camera of
# a level drone facing world x.
BODY_FROM_OPTICAL = (0.5, -0.5, 0.5, -0.5)


def q_mul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def q_rotate(q, v):
    w, x, y, z = q
    p = q_mul(q_mul(q, (0.0, v[0], v[1], v[2])), (w, -x, -y, -z))
    return p[1:]


def q_slerp(a, b, t):
    dot = sum(x * y for x, y in zip(a, b))
    if dot < 0:
        b, dot = tuple(-c for c in b), -dot
    if dot > 0.9995:
        q = tuple(x + t * (y - x) for x, y in zip(a, b))
    else:
        th = np.arccos(dot)
        sa, sb = np.sin((1 - t) * th) / np.sin(th), np.sin(t * th) / np.sin(th)
        q = tuple(sa * x + sb * y for x, y in zip(a, b))
    n = sum(c * c for c in q) ** 0.5
    return tuple(c / n for c in q)


# NED -> ENU world and FRD -> FLU body as cfmpc (deploy/src/px4/frames.rs): q_enu_flu =
# q_enu_ned q_ned_frd q_frd_flu.
ENU_FROM_NED = (0.0, 2 ** -0.5, 2 ** -0.5, 0.0)
FRD_FROM_FLU = (0.0, 1.0, 0.0, 0.0)


def odometry_pose(o):
    """((sample time ns, position ENU, world_from_body ENU/FLU), None) of a VehicleOdometry, or
    (None, (reason, detail)) when it is not a usable NED/FRD pose."""
    if o.pose_frame not in (1, 2):
        return None, ("pose_frame", "pose_frame %d (expected 1 NED or 2 FRD)" % o.pose_frame)
    p, q = [float(v) for v in o.position], [float(v) for v in o.q]
    if not all(np.isfinite(p + q)):
        return None, ("not finite", "position %s, q %s: not finite" % (p, q))
    n = sum(c * c for c in q) ** 0.5
    if abs(n - 1.0) > 1e-2:
        return None, ("not a unit quaternion", "|q| = %.4f (expected 1)" % n)
    q_enu = q_mul(q_mul(ENU_FROM_NED, tuple(c / n for c in q)), FRD_FROM_FLU)
    if q_enu[0] < 0:
        q_enu = tuple(-c for c in q_enu)
    return (int(o.timestamp_sample) * 1000, (p[1], p[0], -p[2]), q_enu), None


class OdometryPoses:
    """Camera poses from PX4's odometry: the body pose at a frame's capture time (interpolated
    between the samples around it) composed with the camera mount of the bundle."""

    def __init__(self, ros, namespace, mount_m, keep_s=2.0, now_ns=time.time_ns):
        """`now_ns` None: a replay (`--replay`), stamps judged against each other only."""
        self.now_ns = now_ns
        ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
        self.reader = ros.reader(ns + "/fmu/out/vehicle_odometry", ros.types["VehicleOdometry"], 50)
        self.mount = [float(v) for v in mount_m]
        self.samples, self.keep_ns = [], int(keep_s * 1e9)

    def poll(self):
        for o in self.reader.take(N=256):
            pose, problem = odometry_pose(o)
            if pose is not None:
                # Judged against the clock before it can become the newest sample: one stamp in
                # the future would otherwise make every later sample look out of order.
                problem = None if self.now_ns is None else stamp_problem(
                    pose[0], self.now_ns(), ODOMETRY_MAX_AGE_NS)
            if problem is None and self.samples and pose[0] <= self.samples[-1][0]:
                problem = ("out of order", "timestamp_sample %d us not after the previous %d us" % (
                    pose[0] // 1000, self.samples[-1][0] // 1000))
            if problem is not None:
                SKIPS.skip("odometry", problem[0], problem[1])
            else:
                self.samples.append(pose)
        if self.samples:
            newest = self.samples[-1][0]
            self.samples = [s for s in self.samples if newest - s[0] <= self.keep_ns]

    def body_at(self, stamp_ns, max_extrapolation_ns=50_000_000):
        """Body position and attitude at `stamp_ns`; None when no sample brackets it or the newest
        is more than 50 ms older than the frame."""
        self.poll()
        s = self.samples
        if not s or stamp_ns < s[0][0] or stamp_ns - s[-1][0] > max_extrapolation_ns:
            return None
        if stamp_ns >= s[-1][0]:
            return s[-1][1], s[-1][2]
        for a, b in zip(s, s[1:]):
            if a[0] <= stamp_ns <= b[0]:
                t = (stamp_ns - a[0]) / max(1, b[0] - a[0])
                p = tuple(x + t * (y - x) for x, y in zip(a[1], b[1]))
                return p, q_slerp(a[2], b[2], t)
        return None

    def camera_at(self, stamp_ns):
        """[px, py, pz, qw, qx, qy, qz] of the camera (world, world_from_camera optical)."""
        body = self.body_at(stamp_ns)
        if body is None:
            return None
        p, q = body
        c = q_rotate(q, self.mount)
        return [p[0] + c[0], p[1] + c[1], p[2] + c[2]] + list(q_mul(q, BODY_FROM_OPTICAL))


class GridPublisher:
    """The grid as a sensor_msgs/Image (32FC1, cols x rows, metres) stamped with its frame: Foxglove's
    Image panel and rqt_image_view show it."""

    def __init__(self, ros, topic, frame_id="camera_optical"):
        self.types = ros.types
        self.writer = ros.writer(topic, ros.types["Image"])
        self.frame_id = frame_id

    def publish(self, stamp_ns, grid, rows, cols):
        ty = self.types
        data = struct.pack("<%df" % (rows * cols), *grid)
        header = ty["Header"](stamp=ty["Time"](sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000),
                              frame_id=self.frame_id)
        self.writer.write(ty["Image"](header=header, height=rows, width=cols, encoding="32FC1", is_bigendian=0,
                                      step=4 * cols, data=list(data)))


# ---------------------------------------------------------------- protocol
def grid_datagram(seq, stamp_ns, pose, grid, rows, cols):
    head = b"CFMP" + struct.pack("<HHIIQ", 1, 2, seq, 0, stamp_ns)
    body = struct.pack("<7d", *pose) + struct.pack("<HHI", rows, cols, 0)
    return head + body + struct.pack("<%df" % len(grid), *grid)


def camera_mount(m):
    """The camera's position in the body (FLU, m) from the bundle's NMPC config."""
    try:
        mount = m["nmpc"]["collision"]["mount"]["position_in_body_m"]
    except (KeyError, TypeError):
        raise SystemExit("perception.py: manifest.json has no nmpc.collision.mount.position_in_body_m")
    if len(mount) != 3 or not all(isinstance(v, (int, float)) and abs(v) < 10 for v in mount):
        raise SystemExit("perception.py: nmpc.collision.mount.position_in_body_m: expected 3 numbers in metres")
    return mount


# ---------------------------------------------------------------- arguments, one check each
def cfmpc_address(text):
    """HOST:PORT, resolved, as a socket address; ValueError saying what was expected."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError("%r: expected HOST:PORT with a port 1..65535, e.g. 127.0.0.1:47800" % text)
    try:
        info = socket.getaddrinfo(host.strip("[]"), int(port), socket.AF_INET, socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError) as e:
        raise ValueError("%r: cannot resolve %s (%s)" % (text, host, e))
    return info[0][4]


def unit_pose(values, what):
    """[px, py, pz, qw, qx, qy, qz] as 7 finite floats with |q| = 1 (within 1e-3, normalised);
    ValueError naming `what`."""
    try:
        v = [float(x) for x in values]
    except ValueError:
        raise ValueError("%s: expected 7 numbers px py pz qw qx qy qz" % what)
    if len(v) != 7 or not all(np.isfinite(v)):
        raise ValueError("%s: expected 7 finite numbers px py pz qw qx qy qz, got %d" % (what, len(v)))
    n = sum(c * c for c in v[3:]) ** 0.5
    if abs(n - 1.0) > 1e-3:
        raise ValueError("%s: the quaternion has norm %.4f (expected 1)" % (what, n))
    return v[:3] + [c / n for c in v[3:]]


def read_poses(path):
    """`name px py pz qw qx qy qz` per line (# comments, blank lines skipped); SystemExit naming
    the file and line of a bad one."""
    try:
        with open(path, "rb") as f:
            text = f.read(64 << 20).decode("utf-8", errors="replace")
    except OSError as e:
        raise SystemExit("perception.py: --poses %s: %s" % (path, e.strerror or e))
    poses = {}
    for n, line in enumerate(text.splitlines(), start=1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        try:
            if len(parts) != 8:
                raise ValueError("expected 8 fields (name px py pz qw qx qy qz), got %d" % len(parts))
            poses[parts[0]] = unit_pose(parts[1:], "pose")
        except ValueError as e:
            raise SystemExit("perception.py: --poses %s:%d: %s" % (path, n, e))
    return poses


def check_args(p, args):
    """Each flag's value checked before anything starts: argparse's error (exit 2) naming it."""
    if args.poses and args.px4_odometry:
        p.error("--poses and --px4-odometry both give camera poses: choose one")
    if args.idle_exit is not None and not (np.isfinite(args.idle_exit) and 0 < args.idle_exit <= 86400):
        p.error("--idle-exit %s: expected seconds in (0, 86400]" % args.idle_exit)
    for flag, topic in (("--ros-image", args.ros_image), ("--grid-topic", args.grid_topic)):
        if topic is not None and not ros_name_ok(topic):
            p.error("%s %r: expected an absolute ROS 2 name like /camera/image_raw" % (flag, topic))
    ns = args.px4_namespace.strip("/")
    if ns and not ros_name_ok("/" + ns):
        p.error("--px4-namespace %r: expected a ROS 2 namespace like drone1" % args.px4_namespace)
    try:
        args.static_pose = unit_pose(args.static_pose.split(","), "--static-pose")
        args.cfmpc_addr = cfmpc_address(args.cfmpc) if args.cfmpc else None
    except ValueError as e:
        p.error(str(e) if str(e).startswith("--") else "--cfmpc " + str(e))


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bundle", default=HERE)
    p.add_argument("--runtime", choices=["tensorrt", "onnxruntime"], default="tensorrt")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--frames", help="folder of PNG frames")
    src.add_argument("--camera", help="camera index or GStreamer pipeline (OpenCV)")
    src.add_argument("--ros-image", metavar="TOPIC",
                     help="a ROS 2 sensor_msgs/Image topic (rgb8, bgr8, rgba8, bgra8, mono8) over DDS")
    p.add_argument("--cfmpc", help="HOST:PORT of cfmpc to send GRID messages to")
    p.add_argument("--print", action="store_true", help="print one JSON line per frame")
    p.add_argument("--poses", help="per-frame camera poses: name px py pz qw qx qy qz")
    p.add_argument("--px4-odometry", action="store_true",
                   help="camera poses from PX4's /fmu/out/vehicle_odometry at each frame's time and the bundle's camera mount")
    p.add_argument("--px4-namespace", default="", help="PX4's UXRCE_DDS_NS")
    p.add_argument("--grid-topic", metavar="TOPIC",
                   help="also publish each grid as a ROS 2 sensor_msgs/Image (32FC1, 7x4, m), e.g. /depthgen/grid")
    p.add_argument("--clock", choices=["monotonic", "system"],
                   help="stamp of camera/folder frames; system = ROS time, which cfmpc --px4 runs on "
                        "[default: system with --px4-odometry, else monotonic]")
    p.add_argument("--replay", action="store_true",
                   help="frames and odometry come from a recording (ros2 bag play keeps the recorded stamps): "
                        "stamps are not judged against this computer's clock, only ordered")
    p.add_argument("--idle-exit", type=float, help="--ros-image: stop after this many seconds without a frame")
    p.add_argument("--static-pose", default="0,0,0,0.5,-0.5,0.5,-0.5",
                   help="px,py,pz,qw,qx,qy,qz when no --poses (default: origin, optical z along world x)")
    args = p.parse_args()
    check_args(p, args)
    poses = read_poses(args.poses) if args.poses else {}
    static = args.static_pose
    perception = Perception(args.bundle, args.runtime)
    ros = Ros2() if (args.ros_image or args.px4_odometry or args.grid_topic) else None
    stamp_clock = None if args.replay else time.time_ns
    odometry = (OdometryPoses(ros, args.px4_namespace, camera_mount(perception.m), now_ns=stamp_clock)
                if args.px4_odometry else None)
    grid_topic = GridPublisher(ros, args.grid_topic) if args.grid_topic else None
    clock = args.clock or ("system" if args.px4_odometry else "monotonic")
    now_ns = time.time_ns if clock == "system" else time.monotonic_ns
    addr = args.cfmpc_addr
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM) if addr else None
    rows, cols = perception.m["grid"]
    if args.ros_image:
        frames = ros2_frames(ros, args.ros_image, args.idle_exit, now_ns=stamp_clock)
    else:
        source = (folder_frames(args.frames) if args.frames
                  else camera_frames(args.camera, perception.m.get("camera_hz")))
        frames = ((name, rgb, now_ns()) for name, rgb in source)
    for seq, (name, rgb, stamp) in enumerate(frames, start=1):
        t0 = time.perf_counter()
        try:
            grid = [float(g) for g in perception.grid(rgb)]
        except FrameError as e:
            SKIPS.skip("frame", e.reason, "%s: %s" % (name, e.detail))
            continue
        ms = (time.perf_counter() - t0) * 1e3
        if odometry is not None:
            pose = odometry.camera_at(stamp)
        else:
            pose = poses.get(name, static)
        if pose is None:
            SKIPS.skip("frame", "no odometry around its time",
                       "%s: no odometry around its time: grid not sent" % name)
        elif sock is not None:
            try:
                sock.sendto(grid_datagram(seq, stamp, pose, grid, rows, cols), addr)
            except OSError as e:
                SKIPS.skip("grid", "send failed", "to %s:%d: %s" % (addr[0], addr[1], e.strerror or e))
        if grid_topic is not None:
            grid_topic.publish(stamp, grid, rows, cols)
        if args.print:
            try:
                print(json.dumps({"frame": name, "grid": grid, "ms": round(ms, 3), "stamp_ns": stamp, "pose": pose}))
            except BrokenPipeError:
                return
    sys.stdout.flush()


if __name__ == "__main__":
    try:
        main()
    except KeyboardInterrupt:
        pass
    finally:
        SKIPS.report()
