"""Copies the public-domain photographs bundled with scikit-image into a folder, as RGB PNGs,
for `pointst3r synth --textures DIR`.

    python models/tools/photos.py --out data/photos
"""
import argparse
import os

import numpy as np
import skimage
from PIL import Image

# Bundled with the scikit-image wheel (no download); synthetic charts and tiny logos left out.
NAMES = ["coffee", "camera", "astronaut", "gravel", "brick", "motorcycle_left", "motorcycle_right",
         "hubble_deep_field", "moon", "grass", "retina", "ihc", "cell", "rocket", "horse",
         "microaneurysms", "chelsea", "coins", "page", "text", "clock_motion", "color"]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    os.makedirs(a.out, exist_ok=True)
    d = os.path.join(os.path.dirname(skimage.__file__), "data")
    n = 0
    for name in NAMES:
        src = next((os.path.join(d, name + e) for e in (".png", ".jpg") if os.path.exists(os.path.join(d, name + e))), None)
        if src is None:
            continue
        img = np.asarray(Image.open(src).convert("RGB"))
        if min(img.shape[:2]) < 128:
            continue
        dst = os.path.join(a.out, name + ".png")
        if not os.path.exists(dst):
            Image.fromarray(img).save(dst)
        n += 1
    print(f"{n} photographs in {a.out}")


if __name__ == "__main__":
    main()
