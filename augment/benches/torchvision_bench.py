#!/usr/bin/env python3
"""Times torchvision.transforms.v2.functional on the 544 x 960 frame of benches/ops.rs, one thread.

    /tmp/tv/bin/python augment/benches/torchvision_bench.py

Prints one JSON line per op with the median of 30 runs in ms.
"""
import json, time
import numpy as np
import torch
import torchvision.transforms.v2.functional as F

torch.set_num_threads(1)
w, h = 960, 544
i = np.arange(w * h, dtype=np.uint32)
x, y = i % w, i // w
img = np.stack([(x * 7 + y * 3) % 256, ((x * 5) ^ (y * 11)) % 256, ((x + 2 * y) // 3) % 256], axis=-1)
t = torch.from_numpy(img.astype(np.uint8).reshape(h, w, 3)).permute(2, 0, 1).contiguous()
ops = {
    "brightness": lambda: F.adjust_brightness(t, 1.2),
    "contrast": lambda: F.adjust_contrast(t, 1.2),
    "saturation": lambda: F.adjust_saturation(t, 1.2),
    "hue": lambda: F.adjust_hue(t, 0.1),
    "gaussian_blur_k3": lambda: F.gaussian_blur(t, [3, 3], [1.0, 1.0]),
    "erase": lambda: F.erase(t, 100, 200, 40, 30, torch.tensor([0.0])[:, None, None]),
    # rgb_to_grayscale(num_output_channels=3) returns an expanded view of one plane;
    # .contiguous() materialises the 3-channel image depthgen returns.
    "grayscale": lambda: F.rgb_to_grayscale(t, num_output_channels=3),
    "grayscale_materialised": lambda: F.rgb_to_grayscale(t, num_output_channels=3).contiguous(),
}
for name, fn in ops.items():
    fn()
    times = []
    for _ in range(30):
        t0 = time.perf_counter(); fn(); times.append(time.perf_counter() - t0)
    print(json.dumps({"bench": "torchvision", "op": name, "median_ms": round(1e3 * float(np.median(times)), 4)}))
