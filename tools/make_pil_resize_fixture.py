"""Writes tests/fixtures/pil_resize.json: Pillow's own resize output for a few small images, so the
Rust resampler (strata_models::image) is checked against Pillow rather than against itself.

Run: python3 -m venv /tmp/v && /tmp/v/bin/pip install pillow numpy && /tmp/v/bin/python tools/make_pil_resize_fixture.py
"""
import json

import numpy as np
import PIL
from PIL import Image

rng = np.random.default_rng(7)
cases = []
# (in_h, in_w, out_h, out_w): up, down, mixed, and a LIBERO-like 256 -> 518 upsample is too big to
# store, so a 16 -> 37 ratio stands in for it.
for in_h, in_w, out_h, out_w in [(5, 7, 11, 13), (16, 12, 5, 4), (9, 16, 14, 6), (16, 16, 37, 37)]:
    img = rng.integers(0, 256, size=(in_h, in_w, 3), dtype=np.uint8)
    for name, flt in [("bicubic", Image.Resampling.BICUBIC), ("bilinear", Image.Resampling.BILINEAR)]:
        rgb = np.asarray(Image.fromarray(img, "RGB").resize((out_w, out_h), flt))
        # Mode "F" (float32 per channel, no intermediate rounding) on the [0,1] image.
        chans = []
        for c in range(3):
            f = Image.fromarray(img[:, :, c].astype(np.float32) / 255.0, "F").resize((out_w, out_h), flt)
            chans.append(np.asarray(f))
        cases.append({
            "filter": name,
            "in_hw": [in_h, in_w],
            "out_hw": [out_h, out_w],
            "input_u8_hwc": img.flatten().tolist(),
            "pil_u8_hwc": rgb.flatten().tolist(),
            "pil_float_chw": np.stack(chans).flatten().astype(float).tolist(),
        })

with open("tests/fixtures/pil_resize.json", "w") as f:
    json.dump({"pillow_version": PIL.__version__, "cases": cases}, f)
print(f"wrote {len(cases)} cases (Pillow {PIL.__version__})")
