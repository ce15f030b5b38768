#!/usr/bin/env python3
"""Every message of a rosbag2 bag as rosbags (an independent reader) deserializes it, as JSON
lines: topic, log time, type, and the fields the Rust test compares with the dataset (images
as their bytes' SHA-256 and, for depth, the values).

Usage: read_rosbag.py BAG_FOLDER
"""
import hashlib
import json
import sys
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore


def stamp(h):
    return h.stamp.sec * 1_000_000_000 + h.stamp.nanosec


def fields(topic, m):
    if topic.endswith("image_raw"):
        data = np.asarray(m.data, dtype=np.uint8).tobytes()
        out = {"stamp": stamp(m.header), "frame_id": m.header.frame_id, "encoding": m.encoding,
               "width": m.width, "height": m.height, "step": m.step,
               "sha256": hashlib.sha256(data).hexdigest()}
        if m.encoding == "16UC1":
            out["depth"] = np.frombuffer(data, dtype="<u2").astype(float).tolist()
        elif m.encoding == "32FC1":
            out["depth"] = [v if np.isfinite(v) else "inf" for v in np.frombuffer(data, dtype="<f4").astype(float)]
        return out
    if topic.endswith("camera_info"):
        return {"stamp": stamp(m.header), "k": m.k.tolist(), "p": m.p.tolist(), "d": m.d.tolist(),
                "model": m.distortion_model, "width": m.width, "height": m.height}
    if topic in ("/tf", "/tf_static"):
        t = m.transforms[0]
        tr, q = t.transform.translation, t.transform.rotation
        return {"stamp": stamp(t.header), "parent": t.header.frame_id, "child": t.child_frame_id,
                "translation": [tr.x, tr.y, tr.z], "rotation_wxyz": [q.w, q.x, q.y, q.z]}
    if topic == "/odom":
        p, q = m.pose.pose.position, m.pose.pose.orientation
        v, w = m.twist.twist.linear, m.twist.twist.angular
        return {"stamp": stamp(m.header), "parent": m.header.frame_id, "child": m.child_frame_id,
                "p": [p.x, p.y, p.z], "q_wxyz": [q.w, q.x, q.y, q.z], "v_body": [v.x, v.y, v.z],
                "w_body": [w.x, w.y, w.z]}
    if topic == "/imu/data_raw":
        a, w = m.linear_acceleration, m.angular_velocity
        return {"stamp": stamp(m.header), "frame_id": m.header.frame_id, "accel": [a.x, a.y, a.z],
                "gyro": [w.x, w.y, w.z], "orientation_covariance0": float(m.orientation_covariance[0])}
    if topic == "/depthgen/labels":
        return {"labels": json.loads(m.data)}
    return {}


def main():
    typestore = get_typestore(Stores.ROS2_HUMBLE)
    with Reader(Path(sys.argv[1])) as reader:
        for conn, t, raw in reader.messages():
            m = typestore.deserialize_cdr(raw, conn.msgtype)
            qos = [q.durability.name.lower() for q in conn.ext.offered_qos_profiles]
            print(json.dumps({"topic": conn.topic, "t": t, "type": conn.msgtype, "durability": qos,
                              **fields(conn.topic, m)}))


if __name__ == "__main__":
    main()
