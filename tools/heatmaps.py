"""Heat maps of the exact traversal: where the exact backend spends its time.

Renders ``scenes/teapot.xml`` with ``exact_aov`` and its statistics types (``exact_nodes``,
``exact_leaves``, ``exact_newton``, ``exact_splits``: per camera ray) and writes one picture
with four panels side by side into ``renders/exact_heatmaps.png``, each on its own scale from 0
(black) to its maximum (white); prints those maxima and the means over the hit pixels.

    .venv/bin/python tools/heatmaps.py [--res 320x240] [--spp 4]
"""

import argparse
from pathlib import Path

import mi_bezier  # noqa: F401  (selects LLVM, registers the plugins)
import mitsuba as mi
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PANELS = ("nodes", "leaves", "newton", "splits")
#: Colour ramp anchors (black, purple, orange, yellow, white).
RAMP = np.array([[0, 0, 0], [0.32, 0.06, 0.42], [0.85, 0.28, 0.18], [0.99, 0.75, 0.2],
                 [1, 1, 1]])


def colour(values, top):
    """Map ``values / top`` through :data:`RAMP` (linear RGB in [0, 1])."""
    x = np.clip(values / max(top, 1e-9), 0.0, 1.0) * (len(RAMP) - 1)
    k = np.minimum(x.astype(int), len(RAMP) - 2)
    f = (x - k)[..., None]
    return RAMP[k] * (1 - f) + RAMP[k + 1] * f


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--res", default="320x240")
    parser.add_argument("--spp", type=int, default=4)
    parser.add_argument("-o", "--output", default=str(ROOT / "renders" / "exact_heatmaps.png"))
    args = parser.parse_args()
    width, height = (int(v) for v in args.res.lower().split("x"))
    mi.set_variant("llvm_ad_rgb")

    scene = mi.load_file(str(ROOT / "scenes" / "teapot.xml"))
    params = mi.traverse(scene)
    key = [k for k in params.keys() if k.endswith("film.size")][0]
    params[key] = [width, height]
    params.update()
    aovs = ",".join(f"{name}:exact_{name}" for name in PANELS) + ",d:depth"
    integrator = mi.load_dict({"type": "exact_aov", "aovs": aovs})
    image = np.array(mi.render(scene, integrator=integrator, spp=args.spp), dtype=np.float64)
    hit = image[..., len(PANELS)] > 0

    panels = []
    for k, name in enumerate(PANELS):
        values = image[..., k]
        top = float(np.percentile(values[hit], 99.5)) if hit.any() else 1.0
        top = max(top, 1.0)
        print(f"{name:>7}: mean over hit pixels {values[hit].mean():.2f}, "
              f"mean over all {values.mean():.2f}, scale 0..{top:.1f} (99.5th percentile)")
        panels.append(colour(values, top))
    gap = np.ones((height, 4, 3))
    picture = np.concatenate([p for panel in panels for p in (panel, gap)][:-1], axis=1)
    srgb = np.where(picture <= 0.0031308, 12.92 * picture,
                    1.055 * np.power(picture, 1 / 2.4) - 0.055)
    bitmap = mi.Bitmap((np.clip(srgb, 0, 1) * 255 + 0.5).astype(np.uint8),
                       mi.Bitmap.PixelFormat.RGB)
    bitmap.write(args.output)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
