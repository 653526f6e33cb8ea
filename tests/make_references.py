"""The regression references of ``tests/test_reference_images.py``: scenes and their renders.

Each reference is an ``exact_path`` render of a small scene, ``K`` passes with seeds
``0 … K-1``, stored as ``tests/references/<name>.exr`` (mean and variance, see
:func:`render_utils.write_exr`). The test renders the same scene with other seeds and compares
with Welch's test. Regenerate the references (after an intended change of the images) with

    .venv/bin/python tests/make_references.py              # all of them
    .venv/bin/python tests/make_references.py glass_vase   # some of them
    .venv/bin/python tests/make_references.py --check      # compare only, write nothing

Importing this module writes nothing; only running it as a script does.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import mi_bezier  # noqa: F401  (before any mi.set_variant)
from mi_bezier import models
import mitsuba as mi

import render_utils

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent
REFERENCE_DIR = TESTS / "references"
#: Seed of the first pass of a reference; tests use :data:`TEST_SEED` (disjoint seeds).
REFERENCE_SEED = 0
TEST_SEED = 1000
#: The command that regenerates the references (quoted in failure messages).
COMMAND = "python tests/make_references.py"


# ---- Scenes ----

def showcase(res_x=48, res_y=30):
    """``scenes/showcase.xml`` (glass, gold, plastic and a textured torus on a sweep)."""
    return mi.load_file(str(ROOT / "scenes" / "showcase.xml"), res_x=res_x, res_y=res_y)


def glass_vase(control_points=None, res_x=36, res_y=48):
    """The glass vase of :func:`mi_bezier.models.vase` in front of an emissive checkerboard,
    under a dim constant sky: every camera ray that meets the vase is refracted onto the
    pattern, so the image depends on the vase's shape and normals directly.

    Args:
        control_points: ``(N, 4, 4, 3)`` patches instead of the vase (e.g. a perturbed vase).
    """
    if control_points is None:
        control_points = models.vase()
    T = mi.ScalarTransform4f
    return mi.load_dict({
        "type": "scene",
        "sensor": {"type": "perspective", "fov": 26,
                   "to_world": T().look_at(origin=[0, -4.2, 1.0], target=[0, 0, 0.75],
                                           up=[0, 0, 1]),
                   "sampler": {"type": "independent"},
                   "film": {"type": "hdrfilm", "width": res_x, "height": res_y,
                            "rfilter": {"type": "gaussian"}}},
        "sky": {"type": "constant", "radiance": {"type": "rgb", "value": 0.3}},
        "backdrop": {"type": "rectangle",
                     "to_world": T().translate([0, 1.5, 0.75]).rotate([1, 0, 0], 90).scale(2.0),
                     "emitter": {"type": "area", "radiance": {
                         "type": "checkerboard",
                         "color0": {"type": "rgb", "value": [1.0, 0.9, 0.7]},
                         "color1": {"type": "rgb", "value": [0.1, 0.2, 0.5]},
                         "to_uv": T().scale([10, 10, 1])}}},
        "vase": {"type": "bezier",
                 "control_points": mi.TensorXf(np.asarray(control_points, np.float32)),
                 "bsdf": {"type": "dielectric", "int_ior": 1.5}},
    })


@dataclass
class Reference:
    """A reference scene: how to load it and how to render it."""

    load: object
    spp: int
    passes: int = 8
    max_depth: int = 8

    def integrator(self):
        return mi.load_dict({"type": "exact_path", "max_depth": self.max_depth})

    def render(self, seed: int) -> render_utils.Estimate:
        return render_utils.render_passes(self.load(), self.integrator(), spp=self.spp,
                                          passes=self.passes, seed=seed)


REFERENCES = {
    "showcase": Reference(showcase, spp=64),
    "glass_vase": Reference(glass_vase, spp=64),
}


def reference_path(name: str) -> Path:
    return REFERENCE_DIR / f"{name}.exr"


# ---- Command line ----

def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("names", nargs="*", metavar="name",
                        help=f"references to render: {', '.join(REFERENCES)} (default: all)")
    parser.add_argument("--check", action="store_true",
                        help="render and compare with the stored references; write nothing")
    args = parser.parse_args(argv)
    unknown = [n for n in args.names if n not in REFERENCES]
    if unknown:
        parser.error(f"unknown reference {', '.join(unknown)} (known: {', '.join(REFERENCES)})")
    mi.set_variant("llvm_ad_rgb")
    status = 0
    for name in args.names or REFERENCES:
        start = time.perf_counter()
        estimate = REFERENCES[name].render(TEST_SEED if args.check else REFERENCE_SEED)
        elapsed = time.perf_counter() - start
        path = reference_path(name)
        if args.check:
            if not path.exists():
                print(f"{name}: {path} is missing")
                status = 1
                continue
            comparison = render_utils.compare(render_utils.read_exr(path), estimate)
            print(f"{name}: {comparison.summary()} ({elapsed:.1f} s)")
            status |= not comparison.passed
        else:
            render_utils.write_exr(path, estimate)
            print(f"{name}: wrote {path} ({path.stat().st_size / 1024:.0f} KiB, "
                  f"{estimate.passes} x {estimate.spp} spp, {elapsed:.1f} s)")
    return status


if __name__ == "__main__":
    sys.exit(main())
