"""Inverse rendering with bicubic patches: recover the Newell teapot's lid and spout from views.

The lid (patches 20-27: knob and lid) and the spout (patches 16-19) of the Newell teapot are
moved rigidly, each by 5 % of the model's bounding-box diagonal. Neither part shares a control
point with the rest of the teapot, so the moved surface does not tear. Starting from that
perturbed model, ``mi.ad.Adam`` recovers the control points of the two parts from a few
rendered views of the true model, with every other patch known.

What is optimised: the 104 distinct control points of the two parts (points that coincide on
shared patch edges and at the knob's pole are one point, so the surface stays closed), as
free 3-D positions, with no knowledge of the rigid motion. Their gradients come from
Mitsuba's ``direct_projective`` integrator on the shape's mesh backend: its silhouette term
(projective sampling of the triangles' silhouette edges) carries most of the information,
the shading (a clay-like diffuse teapot under a uniform sky) the rest. Two choices make it
converge:

- The points are reached through the "large steps" reparameterisation of Nicolet et al.
  (SIGGRAPH Asia 2021), here on the control net: ``points = start + (I + λ L)^-1 u`` with
  ``L`` the graph Laplacian of the nets' grid edges and Adam on ``u``. A gradient on one
  point then moves its neighbours too, which damps the point-by-point noise that lets free
  control points drift along the surface, where images barely constrain them.
- Only silhouettes seen by the camera are differentiated: ``sppi = 0`` drops the projective
  integrator's term for silhouettes seen in reflection (changes of the sky's occlusion). With
  ``sppi = spp`` an iteration of ``--quick`` took about 45 s instead of half a second (2
  shared cores), for no lower error after 17 iterations (0.012 against 0.014).

Both matter (``--quick``, measured): ``--smoothing 0`` (free points) ends at 0.042 of the
diagonal instead of about 0.0025, and ``--integrator prb`` (no silhouette term) at 0.020;
``--integrator prb_projective`` does as well as ``direct_projective`` here (0.0038).

Each iteration prints the loss (mean squared difference to the targets over the views, as
rendered before the step) and the control-point RMS error (over the 104 points, in units of the
model's diagonal, after the step); the last line is ``control-point error: A -> B``.
It writes ``inverse_convergence.png`` (error and relative loss per iteration, log scale) and
``inverse_strip.png`` (start, iterations 10 %, 30 % and 60 % of the way, result, target) into
``--out``.

Usage:
    python examples/inverse_rendering.py [--quick] [--iterations N] [--spp N] [--views N]
        [--resolution N] [--lr RATE] [--smoothing λ] [--integrator NAME] [--seed N]
        [--out DIR] [--model FILE.bpt]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import mi_bezier  # LLVM selection and the `bezier` plugin (before the first set_variant)
import drjit as dr
import mitsuba as mi
from mi_bezier.models import teapot_path

ROOT = Path(__file__).resolve().parents[1]
TEAPOT = teapot_path()  # the Newell teapot shipped in the package

#: The parts that move (patch ranges of the Newell teapot: rim 0-3, body 4-11, handle 12-15,
#: spout 16-19, knob 20-23, lid 24-27, bottom 28-31) and the direction each moves in.
PARTS = {"spout": range(16, 20), "lid": range(20, 28)}
MOVES = {"spout": (0.0, -0.6, 0.8), "lid": (0.5, 0.3, 1.0)}
#: Length of each move, relative to the bounding-box diagonal.
MOVE_LENGTH = 0.05

#: Integrators that differentiate silhouettes (the first is the default).
PROJECTIVE = ["direct_projective", "prb_projective"]

#: Camera (azimuth, elevation) in degrees around the teapot, in order of use: the first four
#: see the spout's tip end-on and from the side and the lid from above.
VIEWS = [(-20, 35), (75, 15), (160, 40), (250, 60), (30, 10), (-110, 25)]
#: The strip's camera.
STRIP_VIEW = (-70, 20)

#: --quick and full runs: iterations, spp, views, resolution (image width), target spp.
SETTINGS = {
    "quick": dict(iterations=40, spp=2, views=4, resolution=96, target_spp=32),
    "full": dict(iterations=80, spp=2, views=6, resolution=128, target_spp=64),
}
#: Adam's first learning rate (a step length, relative to the diagonal), and its last, as a
#: fraction of the first (exponential decay in between).
LEARNING_RATE = 0.0036
LEARNING_RATE_END = 0.2
#: λ of the large-steps reparameterisation.
SMOOTHING = 60.0
#: Tessellation tolerance, relative to the diagonal (coarse: 9.6k triangles, for speed; the
#: moves are rigid, so the fixed topology stays as accurate).
MAX_ERROR = 2e-3


def main(argv=None) -> int:
    args = parse_arguments(argv)
    mi.set_variant("llvm_ad_rgb")
    began = time.perf_counter()

    # ---- The model, its perturbation, the parameters ----
    truth = mi_bezier.load_bpt(args.model)
    if truth.shape[0] != 32:
        raise ValueError(f"{args.model}: expected the 32-patch Newell teapot, got "
                         f"{truth.shape[0]} patches")
    diagonal = bbox_diagonal(truth)
    start = perturb(truth, diagonal)
    free = np.concatenate([np.arange(r.start, r.stop) for r in PARTS.values()])
    net = ControlNet(truth, free)
    smoothing = net.smoothing_operator(args.smoothing)

    scene = mi.load_dict(scene_description(truth, diagonal, args))
    params = mi.traverse(scene)
    key = "teapot.control_points"
    sensors = {sensor.id(): sensor for sensor in scene.sensors()}
    views = [sensors[f"view{k}"] for k in range(args.views)]
    strip_sensor = sensors["view_strip"]

    # ---- Targets: the true model ----
    targets = [mi.render(scene, sensor=s, spp=args.target_spp, seed=10_000 + i)
               for i, s in enumerate(views)]
    strip = [render_strip(scene, strip_sensor, args.target_spp)]  # the target, put last later
    print(f"{len(views)} views of {args.resolution}x{args.resolution * 3 // 4}, {args.spp} spp "
          f"per gradient ({args.target_spp} per target); {net.point_count} control points "
          f"({3 * net.point_count} numbers) free")

    # ---- Optimisation ----
    start_points = net.points(start)
    true_points = net.points(truth)
    fixed = mi.Float(np.where(net.free_mask, 0.0, start).astype(np.float32).ravel())
    opt = mi.ad.Adam(lr=args.lr * diagonal)
    opt["u"] = dr.zeros(mi.Float, 3 * net.point_count)

    def current_points():
        return mi.Float(start_points.astype(np.float32).ravel()) + smoothing(opt["u"])

    def set_control_points(points):
        offsets = dr.gather(mi.Float, points, net.slot_index, net.slot_active)
        params[key] = mi.TensorXf(fixed + offsets, shape=truth.shape)
        params.update()

    def error():
        points = np.array(dr.detach(current_points()), dtype=np.float64).reshape(-1, 3)
        return rms(points - true_points) / diagonal

    errors, losses = [error()], []
    snapshots = sorted({max(1, args.iterations * k // 10) for k in (1, 3, 6)} - {args.iterations})
    set_control_points(current_points())
    strip.insert(0, render_strip(scene, strip_sensor, args.target_spp))
    print(f"{'iteration':>9} {'loss':>10} {'error':>9}")
    print(f"{0:9d} {'':>10} {errors[0]:9.5f}")
    for it in range(1, args.iterations + 1):
        decay = LEARNING_RATE_END ** ((it - 1) / max(args.iterations - 1, 1))
        opt.set_learning_rate(args.lr * diagonal * decay)
        set_control_points(current_points())
        loss = mi.Float(0.0)
        for i, sensor in enumerate(views):
            seed = args.seed * 1_000_003 + it * len(views) + i
            image = mi.render(scene, params, sensor=sensor, spp=args.spp, seed=seed)
            loss += dr.mean(dr.square(image - targets[i]), axis=None) / len(views)
        dr.backward(loss)
        opt.step()
        losses.append(float(np.ravel(loss)[0]))
        errors.append(error())
        print(f"{it:9d} {losses[-1]:10.6f} {errors[-1]:9.5f}", flush=True)
        if it in snapshots:
            set_control_points(current_points())
            strip.insert(-1, render_strip(scene, strip_sensor, args.target_spp))
    set_control_points(current_points())
    strip.insert(-1, render_strip(scene, strip_sensor, args.target_spp))

    # ---- Output ----
    args.out.mkdir(parents=True, exist_ok=True)
    labels = ["start"] + [str(it) for it in snapshots] + [str(args.iterations), "target"]
    write_strip(args.out / "inverse_strip.png", strip, labels)
    write_convergence_plot(args.out / "inverse_convergence.png", errors, losses)
    print(f"wrote {args.out / 'inverse_strip.png'} and {args.out / 'inverse_convergence.png'}")
    print(f"time: {time.perf_counter() - began:.1f} s")
    print(f"control-point error: {errors[0]:.5f} -> {errors[-1]:.5f}")
    return 0


def parse_arguments(argv):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="fewer views, iterations and pixels (under a minute on 2 cores)")
    parser.add_argument("--iterations", type=int, help="Adam steps")
    parser.add_argument("--spp", type=int, help="samples per pixel of each gradient render")
    parser.add_argument("--views", type=int, help=f"number of views (1 to {len(VIEWS)})")
    parser.add_argument("--resolution", type=int, help="image width in pixels (height: 3/4)")
    parser.add_argument("--lr", type=float, default=LEARNING_RATE,
                        help="Adam's first learning rate, relative to the model's diagonal")
    parser.add_argument("--smoothing", type=float, default=SMOOTHING,
                        help="λ of the large-steps reparameterisation (0: free points)")
    parser.add_argument("--integrator", choices=PROJECTIVE + ["prb"], default=PROJECTIVE[0],
                        help="differentiable integrator (prb: no silhouette term)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the gradient renders")
    parser.add_argument("--out", type=Path, default=ROOT / "renders",
                        help="folder for the plot and the strip (default: renders/)")
    parser.add_argument("--model", type=Path, default=TEAPOT,
                        help="the Newell teapot's .bpt file")
    args = parser.parse_args(argv)
    defaults = SETTINGS["quick" if args.quick else "full"]
    for name, value in defaults.items():
        if getattr(args, name, None) is None:
            setattr(args, name, value)
    if not 1 <= args.views <= len(VIEWS):
        parser.error(f"--views must be between 1 and {len(VIEWS)}")
    for name in ("iterations", "spp", "resolution"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be positive")
    if args.smoothing < 0:
        parser.error("--smoothing must not be negative")
    return args


# ---- The model and its control net ----

def bbox_diagonal(control_points) -> float:
    points = control_points.reshape(-1, 3)
    return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))


def perturb(control_points, diagonal):
    """The control points with each part of :data:`PARTS` translated along its
    :data:`MOVES` direction by ``MOVE_LENGTH * diagonal``."""
    moved = control_points.copy()
    for name, patches in PARTS.items():
        direction = np.asarray(MOVES[name], dtype=np.float64)
        moved[patches.start:patches.stop] += MOVE_LENGTH * diagonal * direction \
            / np.linalg.norm(direction)
    return moved


class ControlNet:
    """The distinct control points of some patches, and how the patches' slots read them.

    Args:
        control_points: ``(N, 4, 4, 3)`` array; coinciding points of the ``free`` patches
            (shared edges, poles) become one point.
        free: indices of the patches whose points are parameters.
    """

    def __init__(self, control_points, free):
        self.free = np.asarray(free)
        points = control_points[self.free].reshape(-1, 3)
        _, first, inverse = np.unique(points, axis=0, return_index=True, return_inverse=True)
        #: ``(len(free), 4, 4)``: the distinct point of each slot of each free patch.
        self.point_of_slot = inverse.reshape(len(self.free), 4, 4)
        self.point_count = len(first)
        slots = np.full(control_points.shape[:3], -1, dtype=np.int64)
        slots[self.free] = self.point_of_slot
        #: ``(N, 4, 4, 3)`` bool: the coordinates that are parameters.
        self.free_mask = np.repeat((slots >= 0)[..., None], 3, axis=-1)
        # Per coordinate of the (N, 4, 4, 3) buffer: where to read it in the (3 U,) points.
        coordinate = 3 * np.maximum(slots, 0)[..., None] + np.arange(3)
        self.slot_index = mi.UInt32(coordinate.ravel().astype(np.uint32))
        self.slot_active = mi.Bool(self.free_mask.ravel())

    def points(self, control_points):
        """The ``(U, 3)`` distinct points of ``control_points`` (same layout as the net's)."""
        out = np.empty((self.point_count, 3))
        out[self.point_of_slot.ravel()] = control_points[self.free].reshape(-1, 3)
        return out

    def laplacian(self):
        """``(U, U)`` graph Laplacian of the nets' grid edges (``P[i][j]`` to ``P[i+1][j]``
        and ``P[i][j+1]``; an edge collapsed at a pole is no edge)."""
        adjacency = np.zeros((self.point_count, self.point_count))
        grid = self.point_of_slot
        for a, b in ((grid[:, :-1, :], grid[:, 1:, :]), (grid[:, :, :-1], grid[:, :, 1:])):
            a, b = a.ravel(), b.ravel()
            keep = a != b
            adjacency[a[keep], b[keep]] = adjacency[b[keep], a[keep]] = 1.0
        return np.diag(adjacency.sum(axis=1)) - adjacency

    def smoothing_operator(self, smoothing):
        """``u -> (I + λ L)^-1 u`` on ``(3 U,)`` Dr.Jit arrays (differentiable; the
        identity for ``λ = 0``)."""
        if smoothing == 0:
            return lambda u: u
        count = self.point_count
        inverse = np.linalg.inv(np.eye(count) + smoothing * self.laplacian())
        weights = mi.Float(inverse.astype(np.float32).ravel())
        rows = dr.arange(mi.UInt32, count)
        columns = mi.UInt32(np.tile(np.arange(count), count).astype(np.uint32))

        def apply(u):
            out = dr.zeros(mi.Float, 3 * count)
            for c in range(3):
                column = dr.gather(mi.Float, u, 3 * columns + c)
                dr.scatter(out, dr.block_sum(weights * column, count), 3 * rows + c)
            return out
        return apply


def rms(differences) -> float:
    return float(np.sqrt(np.mean(np.sum(differences ** 2, axis=-1))))


# ---- The scene ----

def scene_description(control_points, diagonal, args):
    """The teapot (diffuse, under a uniform sky), ``args.views`` cameras and the strip's."""
    integrator = {"type": args.integrator}
    if args.integrator in PROJECTIVE:
        integrator["sppi"] = 0  # no gradient of silhouettes seen in reflection (see above)
    scene = {
        "type": "scene",
        "integrator": integrator,
        "sky": {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}},
        "teapot": {"type": "bezier",
                   "control_points": mi.TensorXf(control_points.astype(np.float32)),
                   "flip_normals": True, "max_error": MAX_ERROR * diagonal,
                   "bsdf": {"type": "diffuse",
                            "reflectance": {"type": "rgb", "value": [0.75, 0.55, 0.35]}}},
    }
    centre = 0.5 * (control_points.reshape(-1, 3).min(0) + control_points.reshape(-1, 3).max(0))
    width = args.resolution
    for k, view in enumerate(VIEWS[:args.views]):
        scene[f"view{k}"] = camera(centre, 1.33 * diagonal, view, width, width * 3 // 4)
    scene["view_strip"] = camera(centre, 1.2 * diagonal, STRIP_VIEW, 200, 150)
    return scene


def camera(centre, distance, view, width, height):
    azimuth, elevation = np.radians(view)
    direction = np.array([np.cos(azimuth) * np.cos(elevation),
                          np.sin(azimuth) * np.cos(elevation), np.sin(elevation)])
    return {"type": "perspective", "fov": 42.0,
            "to_world": mi.ScalarTransform4f().look_at(
                origin=(centre + distance * direction).tolist(), target=centre.tolist(),
                up=[0, 0, 1]),
            # sample_border: silhouettes that cross the image's border are differentiated too.
            "film": {"type": "hdrfilm", "width": width, "height": height,
                     "rfilter": {"type": "box"}, "pixel_format": "rgb", "sample_border": True},
            "sampler": {"type": "independent"}}


def render_strip(scene, sensor, spp):
    with dr.suspend_grad():
        return np.array(mi.render(scene, sensor=sensor, spp=spp, seed=1))


# ---- Pictures ----

def write_strip(path, images, labels):
    """The images side by side, with white gaps and a label in each corner, as an 8-bit
    sRGB PNG."""
    gap = np.ones((images[0].shape[0], 4, 3), dtype=np.float32)
    row = []
    for image, label in zip(images, labels):
        image = np.array(image[..., :3], dtype=np.float32)
        _text(image, label, 6, 6, (0.0, 0.0, 0.0))
        row += [gap, image] if row else [image]
    write_png(path, np.concatenate(row, axis=1))


def write_png(path, image):
    bitmap = mi.Bitmap(mi.TensorXf(np.ascontiguousarray(image, dtype=np.float32)))
    bitmap = bitmap.convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.UInt8, srgb_gamma=True)
    bitmap.write(str(path))


def write_convergence_plot(path, errors, losses, width=560, height=320):
    """Error (of the diagonal) and loss / first loss against the iteration, log scale."""
    image = np.ones((height, width, 3), dtype=np.float32)
    left, right, top, bottom = 56, width - 16, 34, height - 40
    decades = (-4, 0)

    def to_pixel(it, value):
        x = left + (right - left) * it / max(len(errors) - 1, 1)
        y = np.log10(np.clip(value, 10.0 ** decades[0], 10.0 ** decades[1]))
        return x, bottom - (bottom - top) * (y - decades[0]) / (decades[1] - decades[0])

    grey, black = (0.85, 0.85, 0.85), (0.0, 0.0, 0.0)
    for d in range(decades[0], decades[1] + 1):
        _, y = to_pixel(0, 10.0 ** d)
        _line(image, left, y, right, y, grey)
        _text(image, f"1e{d}" if d else "1", left - 8, y - 5, black, align="right")
    step = 10 if len(errors) <= 120 else 50
    for it in range(0, len(errors), step):
        x, _ = to_pixel(it, 1.0)
        _line(image, x, bottom, x, bottom + 4, black)
        _text(image, str(it), x, bottom + 8, black, align="centre")
    _line(image, left, top, left, bottom, black)
    _line(image, left, bottom, right, bottom, black)
    _text(image, "iteration", (left + right) / 2, height - 16, black, align="centre")
    blue, orange = (0.12, 0.35, 0.75), (0.9, 0.45, 0.05)
    curves = ((errors, blue, "control-point error / diagonal"),
              ([1.0] + [v / losses[0] for v in losses] if losses else [1.0],
               orange, "loss / first loss"))
    for k, (values, colour, label) in enumerate(curves):
        for it in range(len(values) - 1):
            _line(image, *to_pixel(it, values[it]), *to_pixel(it + 1, values[it + 1]), colour,
                  thick=True)
        x = left + 12 + 290 * k
        _line(image, x, 16, x + 18, 16, colour, thick=True)
        _text(image, label, x + 24, 11, black)
    write_png(path, image)


def _line(image, x0, y0, x1, y1, colour, thick=False):
    n = int(max(abs(x1 - x0), abs(y1 - y0))) * 2 + 2
    xs = np.rint(np.linspace(x0, x1, n)).astype(int)
    ys = np.rint(np.linspace(y0, y1, n)).astype(int)
    offsets = ((0, 0), (1, 0), (0, 1), (1, 1)) if thick else ((0, 0),)
    for dx, dy in offsets:
        x, y = xs + dx, ys + dy
        keep = (x >= 0) & (x < image.shape[1]) & (y >= 0) & (y < image.shape[0])
        image[y[keep], x[keep]] = colour


#: A 3 x 5 pixel font (rows top to bottom, "#" set) for the plot's labels.
_GLYPHS = {
    "0": "###|#.#|#.#|#.#|###", "1": ".#.|##.|.#.|.#.|###", "2": "##.|..#|.#.|#..|###",
    "3": "##.|..#|.#.|..#|##.", "4": "#.#|#.#|###|..#|..#", "5": "###|#..|##.|..#|##.",
    "6": ".##|#..|###|#.#|###", "7": "###|..#|.#.|.#.|.#.", "8": "###|#.#|###|#.#|###",
    "9": "###|#.#|###|..#|##.", "-": "...|...|###|...|...", "/": "..#|..#|.#.|#..|#..",
    ".": "...|...|...|...|.#.", " ": "...|...|...|...|...", "a": "...|##.|.##|#.#|###",
    "c": "...|.##|#..|#..|.##", "d": "..#|.##|#.#|#.#|.##", "e": "...|###|#.#|##.|.##",
    "f": ".##|#..|##.|#..|#..", "g": "...|###|#.#|.##|##.", "i": ".#.|...|.#.|.#.|.#.",
    "l": "#..|#..|#..|#..|.##", "n": "...|##.|#.#|#.#|#.#", "o": "...|.#.|#.#|#.#|.#.",
    "p": "...|##.|#.#|##.|#..", "r": "...|#.#|##.|#..|#..", "s": "...|.##|##.|..#|##.",
    "t": ".#.|###|.#.|.#.|..#", "m": "...|###|###|#.#|#.#",
}


def _text(image, text, x, y, colour, align="left", scale=2):
    advance = 4 * scale
    if align == "right":
        x -= advance * len(text)
    elif align == "centre":
        x -= advance * len(text) / 2
    x, y = int(round(x)), int(round(y))
    for k, char in enumerate(text):
        rows = _GLYPHS.get(char, _GLYPHS[" "]).split("|")
        for r, row in enumerate(rows):
            for c, bit in enumerate(row):
                if bit == "#":
                    x0, y0 = x + k * advance + c * scale, y + r * scale
                    image[max(y0, 0):y0 + scale, max(x0, 0):x0 + scale] = colour


if __name__ == "__main__":
    sys.exit(main())
