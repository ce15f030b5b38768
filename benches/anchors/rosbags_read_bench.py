#!/usr/bin/env python3
"""Anchor of `depthgen bench --only rosbag`: PyPI rosbags reading a bag and deserializing every
message (what a Python pipeline does before it can even look at a pixel), timed, one JSON line.
The colour and depth pixels are viewed as numpy arrays, not decoded further.

Usage: rosbags_read_bench.py BAG (a .mcap or a bag folder)
"""
import importlib.metadata
import json
import sys
import time
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader


def main():
    bag = Path(sys.argv[1])
    start = time.perf_counter()
    cpu0 = time.process_time()
    messages = images = 0
    first = last = None
    with AnyReader([bag]) as reader:
        for conn, t, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            messages += 1
            if conn.msgtype == "sensor_msgs/msg/Image":
                np.asarray(msg.data).reshape(msg.height, msg.step)
                images += 1
            first = t if first is None else first
            last = t
    seconds = time.perf_counter() - start
    duration = (last - first) * 1e-9 if messages else 0.0
    print(json.dumps({"anchor": "rosbags", "rosbags": importlib.metadata.version("rosbags"),
                      "messages": messages, "images": images, "read_s": seconds,
                      "cpu_s": time.process_time() - cpu0, "recording_s": duration,
                      "x_real_time": duration / seconds if seconds else None}))


if __name__ == "__main__":
    main()
