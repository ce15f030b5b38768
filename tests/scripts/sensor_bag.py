#!/usr/bin/env python3
"""Writes a drone recording as a RealSense + PX4 rig would, with PyPI rosbags and Pillow (an
independent writer, serializer and codecs), from the frames of a depthgen rosbag2 bag SRC (colour
rgb8, depth 32FC1 in metres, CameraInfo, /odom, /tf_static).

  colour   bgr8 Image, or JPEG CompressedImage (quality 95, ".../image_raw/compressed")
  depth    16UC1 millimetres Image, or compressedDepth PNG (".../compressedDepth"), with holes
  odometry nav_msgs/Odometry (copied), or px4_msgs/VehicleOdometry (NED / FRD, as PX4 publishes)

Holes (depth 0), the same in every frame, by grid cell (4 x 7 cells over the image, cell (r, c)
spanning rows r*H//4 .. (r+1)*H//4 and columns c*W//7 .. (c+1)*W//7):
  cell (0, 0): every pixel; cell (3, 6): all but every 10th pixel; cell (1, 3): every 7th pixel.
Prints one JSON line: the holes and the frames written.

Usage: sensor_bag.py SRC DST --storage mcap|sqlite3[-zstd] --color bgr8|jpeg --depth 16uc1|png
                     --odometry nav|px4
"""
import argparse
import io
import json
import struct
from pathlib import Path

import numpy as np
from PIL import Image as PilImage
from rosbags.rosbag2 import CompressionFormat, CompressionMode, Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

PX4_ODOMETRY = """
uint64 timestamp
uint64 timestamp_sample
uint8 POSE_FRAME_UNKNOWN = 0
uint8 POSE_FRAME_NED = 1
uint8 POSE_FRAME_FRD = 2
uint8 pose_frame
float32[3] position
float32[4] q
uint8 VELOCITY_FRAME_UNKNOWN = 0
uint8 VELOCITY_FRAME_NED = 1
uint8 VELOCITY_FRAME_FRD = 2
uint8 VELOCITY_FRAME_BODY_FRD = 3
uint8 velocity_frame
float32[3] velocity
float32[3] angular_velocity
float32[3] position_variance
float32[3] orientation_variance
float32[3] velocity_variance
uint8 reset_counter
int8 quality
"""

COLOR = "/camera/camera/color/image_raw"
DEPTH = "/camera/camera/aligned_depth_to_color/image_raw"
INFO = "/camera/camera/color/camera_info"


def cells(h, w):
    return lambda r, c: (slice(r * h // 4, (r + 1) * h // 4), slice(c * w // 7, (c + 1) * w // 7))


def punch_holes(mm):
    """Sets the documented holes to 0 in a (H, W) uint16 depth image."""
    cell = cells(*mm.shape)
    mm[cell(0, 0)] = 0
    block = mm[cell(3, 6)]
    keep = np.zeros(block.size, dtype=bool)
    keep[::10] = True
    block[~keep.reshape(block.shape)] = 0
    block = mm[cell(1, 3)]
    holes = np.zeros(block.size, dtype=bool)
    holes[::7] = True
    block[holes.reshape(block.shape)] = 0


def quat_matrix(x, y, z, w):
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_quat(m):
    """(w, x, y, z) of a rotation matrix (Shepperd's method)."""
    t = np.trace(m)
    if t > 0:
        s = 2 * np.sqrt(1 + t)
        q = [s / 4, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2 * np.sqrt(1 + m[i, i] - m[j, j] - m[k, k])
        q = [0.0] * 4
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = s / 4
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    return np.array(q)


# ENU world -> NED world and FLU body -> FRD body (each its own inverse).
NED_FROM_ENU = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1]], dtype=float)
FRD_FROM_FLU = np.diag([1.0, -1.0, -1.0])


def px4_odometry(ts, odom, stamp_ns):
    """nav_msgs/Odometry (ENU pose, FLU twist in the body) as PX4's VehicleOdometry."""
    p, o = odom.pose.pose.position, odom.pose.pose.orientation
    enu_from_flu = quat_matrix(o.x, o.y, o.z, o.w)
    ned_from_frd = NED_FROM_ENU @ enu_from_flu @ FRD_FROM_FLU
    lin, ang = odom.twist.twist.linear, odom.twist.twist.angular
    v_world = enu_from_flu @ np.array([lin.x, lin.y, lin.z])
    f32 = lambda a: np.asarray(a, dtype=np.float32)
    return ts.types["px4_msgs/msg/VehicleOdometry"](
        timestamp=stamp_ns // 1000, timestamp_sample=stamp_ns // 1000, pose_frame=1,
        position=f32(NED_FROM_ENU @ np.array([p.x, p.y, p.z])), q=f32(matrix_quat(ned_from_frd)),
        velocity_frame=1, velocity=f32(NED_FROM_ENU @ v_world),
        angular_velocity=f32(FRD_FROM_FLU @ np.array([ang.x, ang.y, ang.z])),
        position_variance=f32([0, 0, 0]), orientation_variance=f32([0, 0, 0]),
        velocity_variance=f32([0, 0, 0]), reset_counter=0, quality=100)


def encode(img, fmt, **kw):
    out = io.BytesIO()
    img.save(out, format=fmt, **kw)
    return np.frombuffer(out.getvalue(), dtype=np.uint8)


def color_message(ts, msg, kind):
    rgb = np.asarray(msg.data, dtype=np.uint8).reshape(msg.height, msg.width, 3)
    if kind == "jpeg":
        data = encode(PilImage.fromarray(rgb), "JPEG", quality=95)
        return COLOR + "/compressed", ts.types["sensor_msgs/msg/CompressedImage"](
            header=msg.header, format="rgb8; jpeg compressed bgr8", data=data)
    bgr = np.ascontiguousarray(rgb[:, :, ::-1]).reshape(-1)
    return COLOR, ts.types["sensor_msgs/msg/Image"](
        header=msg.header, height=msg.height, width=msg.width, encoding="bgr8",
        is_bigendian=0, step=msg.width * 3, data=bgr)


def depth_message(ts, msg, kind):
    assert msg.encoding == "32FC1", msg.encoding
    z = np.frombuffer(bytes(msg.data), dtype="<f4").reshape(msg.height, msg.width)
    ok = np.isfinite(z) & (z > 0) & (z < 65.535)
    mm = np.where(ok, np.round(np.where(ok, z, 0) * 1000), 0).astype(np.uint16)
    punch_holes(mm)
    if kind == "png":
        png = encode(PilImage.fromarray(mm), "PNG")
        data = np.concatenate([np.frombuffer(struct.pack("<iff", 0, 0.0, 0.0), np.uint8), png])
        return DEPTH + "/compressedDepth", ts.types["sensor_msgs/msg/CompressedImage"](
            header=msg.header, format="16UC1; compressedDepth png", data=data)
    return DEPTH, ts.types["sensor_msgs/msg/Image"](
        header=msg.header, height=msg.height, width=msg.width, encoding="16UC1",
        is_bigendian=0, step=msg.width * 2, data=mm.astype("<u2").view(np.uint8).reshape(-1))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("src", type=Path)
    ap.add_argument("dst", type=Path)
    ap.add_argument("--storage", choices=["mcap", "sqlite3", "mcap-zstd", "sqlite3-zstd"],
                    required=True, help="-zstd: rosbag2's file compression (.mcap.zstd, .db3.zstd)")
    ap.add_argument("--color", choices=["bgr8", "jpeg"], required=True)
    ap.add_argument("--depth", choices=["16uc1", "png"], required=True)
    ap.add_argument("--odometry", choices=["nav", "px4"], required=True)
    a = ap.parse_args()
    ts = get_typestore(Stores.ROS2_HUMBLE)
    ts.register(get_types_from_msg(PX4_ODOMETRY, "px4_msgs/msg/VehicleOdometry"))
    storage = StoragePlugin.MCAP if a.storage.startswith("mcap") else StoragePlugin.SQLITE3
    frames = 0
    writer = Writer(a.dst, version=9, storage_plugin=storage)
    if a.storage.endswith("-zstd"):
        writer.set_compression(CompressionMode.FILE, CompressionFormat.ZSTD)
    with Reader(a.src) as reader, writer:
        conns = {}

        def write(topic, msgtype, msg, t):
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
            writer.write(conns[topic], t, ts.serialize_cdr(msg, msgtype))

        for c, t, raw in reader.messages():
            msg = ts.deserialize_cdr(raw, c.msgtype)
            if c.topic == COLOR:
                topic, out = color_message(ts, msg, a.color)
                write(topic, type(out).__msgtype__, out, t)
                frames += 1
            elif c.topic == DEPTH:
                topic, out = depth_message(ts, msg, a.depth)
                write(topic, type(out).__msgtype__, out, t)
            elif c.topic == "/odom" and a.odometry == "px4":
                stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
                write("/fmu/out/vehicle_odometry", "px4_msgs/msg/VehicleOdometry",
                      px4_odometry(ts, msg, stamp), stamp)
            elif c.topic in (INFO, "/tf_static", "/odom"):
                write(c.topic, c.msgtype, msg, t)
    print(json.dumps({"frames": frames, "holes": {"full": [[0, 0]], "nine_tenths": [[3, 6]],
                                                  "one_seventh": [[1, 3]]}}))


if __name__ == "__main__":
    main()
