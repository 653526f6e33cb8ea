"""Statistical comparison of rendered images (a library for the render tests; no tests inside).

A Monte Carlo image is estimated from ``K`` independent passes (:func:`render_passes`): the
per-pixel mean of the passes and the variance of that mean, ``s² / K`` with ``s²`` the sample
variance of the passes. Two such estimates are compared pixel by pixel and channel by channel
with Welch's two-sample test (:func:`compare`):

    z = (mean_a - mean_b) / sqrt(var_a + var_b),

whose p-value comes from Student's t distribution with the Welch–Satterthwaite degrees of
freedom (a variance estimated from 8 passes has heavy tails: the normal distribution would
reject far more often than the nominal α). The level of each single test is Šidák-corrected
so that the whole image has a false-alarm rate ``α`` (default 0.01): ``1 - (1 - α)^(1/n)``
with ``n`` the number of tests (pixels × channels). A pixel passes when all its channels pass;
the images agree when at least :data:`PASS_FRACTION` of the pixels pass (as Mitsuba's own
``test_renders.py`` does).

References are stored as EXR files with mean and variance channels (:func:`write_exr`,
:func:`read_exr`); :func:`assert_same` writes error images into :data:`OUTPUT_DIR` when two
estimates disagree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from statistics import NormalDist

import numpy as np

import mitsuba as mi

#: Overall false-alarm probability of one image comparison.
ALPHA = 0.01
#: Fraction of pixels that must pass for two images to agree.
PASS_FRACTION = 0.9975
#: Where :func:`assert_same` writes error images (ignored by git).
OUTPUT_DIR = Path(__file__).resolve().parent / "_output"
#: Variance added to every test, ``(RTOL · |mean|)² + ATOL²``, with infinite degrees of
#: freedom: pixels that both estimates see without noise (a constant environment, an emitter
#: seen directly) then pass when they agree up to float32 rounding of the accumulation.
RTOL = 1e-3
ATOL = 1e-5
#: Above this many degrees of freedom the t distribution is replaced by the normal one.
NORMAL_DOF = 500.0


@dataclass
class Estimate:
    """A Monte Carlo image estimated from independent passes.

    Attributes:
        mean: ``(H, W, C)`` float64, the mean of the passes.
        var: ``(H, W, C)`` float64, the estimated variance of ``mean`` (sample variance of
            the passes divided by their number).
        passes: number of passes ``K`` (the variance has ``K - 1`` degrees of freedom).
        spp: samples per pixel of each pass.
    """

    mean: np.ndarray
    var: np.ndarray
    passes: int
    spp: int

    @property
    def shape(self):
        return self.mean.shape


@dataclass
class Comparison:
    """The outcome of :func:`compare`.

    Attributes:
        z: ``(H, W, C)`` Welch statistic ``(a - b) / sqrt(var_a + var_b + floor)``.
        p: ``(H, W, C)`` two-sided p-values.
        level: the corrected level of each single test.
        pixel_pass: ``(H, W)`` bool, all channels of the pixel pass.
        pass_fraction: fraction of pixels that pass.
    """

    z: np.ndarray
    p: np.ndarray
    level: float
    pixel_pass: np.ndarray
    pass_fraction: float

    @property
    def passed(self) -> bool:
        return self.pass_fraction >= PASS_FRACTION

    def summary(self) -> str:
        failed = int((~self.pixel_pass).sum())
        return (f"{100 * self.pass_fraction:.2f} % of pixels pass ({failed} of "
                f"{self.pixel_pass.size} fail; needed {100 * PASS_FRACTION:.2f} %), "
                f"max |z| {np.max(np.abs(self.z)):.2f}, level {self.level:.2e}")


# ---- Rendering ----

def render_passes(scene, integrator=None, spp: int = 64, passes: int = 8, seed: int = 0,
                  sensor=0) -> Estimate:
    """Render ``scene`` ``passes`` times with seeds ``seed, seed + 1, …``.

    Args:
        scene: an ``mi.Scene``.
        integrator: an ``mi.Integrator``, or ``None`` for the scene's own.
        spp: samples per pixel of each pass.
        passes: number of independent passes ``K >= 2``.
        seed: seed of the first pass; estimates that are compared must use disjoint seeds.
        sensor: index (or ``mi.Sensor``) of the sensor.

    Returns:
        The :class:`Estimate` of the image.
    """
    if passes < 2:
        raise ValueError("render_passes: at least 2 passes are needed to estimate a variance")
    images = np.stack([np.array(mi.render(scene, integrator=integrator, sensor=sensor,
                                          spp=spp, seed=seed + k), dtype=np.float64)
                       for k in range(passes)])
    return Estimate(images.mean(axis=0), images.var(axis=0, ddof=1) / passes, passes, spp)


# ---- Statistics ----

def compare(a: Estimate, b: Estimate, alpha: float = ALPHA) -> Comparison:
    """Welch's test of ``a`` against ``b``, per pixel and channel (see the module docstring).

    Args:
        a, b: estimates of images of the same shape ``(H, W, C)``.
        alpha: false-alarm probability of the whole image.
    """
    if a.mean.shape != b.mean.shape:
        raise ValueError(f"compare: images of shapes {a.mean.shape} and {b.mean.shape}")
    floor = (RTOL * np.maximum(np.abs(a.mean), np.abs(b.mean))) ** 2 + ATOL ** 2
    var = a.var + b.var + floor
    z = (a.mean - b.mean) / np.sqrt(var)
    # Welch–Satterthwaite; the floor counts as known exactly (infinite degrees of freedom).
    with np.errstate(divide="ignore", invalid="ignore"):
        dof = np.square(var) / (np.square(a.var) / (a.passes - 1)
                                + np.square(b.var) / (b.passes - 1))
    dof = np.where(np.isfinite(dof), dof, np.inf)
    p = student_t_two_sided(z, dof)
    tests = z.size
    level = -math.expm1(math.log1p(-alpha) / tests)  # Šidák: 1 - (1 - α)^(1/n)
    pixel_pass = np.all(p > level, axis=-1) if z.ndim == 3 else p > level
    return Comparison(z, p, level, pixel_pass, float(pixel_pass.mean()))


def student_t_two_sided(t, dof):
    """Two-sided tail probability ``P(|T| >= |t|)`` of Student's t with ``dof`` degrees of
    freedom (array arguments, broadcast; ``dof = inf`` gives the normal distribution)."""
    t, dof = np.broadcast_arrays(np.abs(np.asarray(t, np.float64)),
                                 np.asarray(dof, np.float64))
    normal = np.vectorize(math.erfc, otypes=[np.float64])(t / math.sqrt(2.0))
    small = dof <= NORMAL_DOF
    if not small.any():
        return normal
    nu = np.where(small, dof, 1.0)
    x = nu / (nu + t * t)
    # P(|T| >= t) = I_x(ν/2, 1/2), the regularized incomplete beta function.
    return np.where(small, _incomplete_beta(nu / 2.0, np.full_like(nu, 0.5), x), normal)


def _incomplete_beta(a, b, x):
    """Regularized incomplete beta ``I_x(a, b)`` for arrays (continued fraction, Lentz)."""
    lgamma = np.vectorize(math.lgamma, otypes=[np.float64])
    x = np.clip(x, 0.0, 1.0)
    # The continued fraction converges fast for x < (a + 1) / (a + b + 2); use the symmetry
    # I_x(a, b) = 1 - I_{1-x}(b, a) elsewhere.
    swap = x > (a + 1.0) / (a + b + 2.0)
    a2, b2, x2 = np.where(swap, b, a), np.where(swap, a, b), np.where(swap, 1.0 - x, x)
    with np.errstate(divide="ignore"):
        log_front = (lgamma(a2 + b2) - lgamma(a2) - lgamma(b2) + a2 * np.log(x2)
                     + b2 * np.log1p(-x2))
    front = np.exp(log_front) / a2
    tiny = 1e-300
    c = np.ones_like(x2)
    d = 1.0 - (a2 + b2) * x2 / (a2 + 1.0)
    d = 1.0 / np.where(np.abs(d) < tiny, tiny, d)
    f = d.copy()
    for m in range(1, 301):
        for numerator in (m * (b2 - m) * x2 / ((a2 + 2 * m - 1) * (a2 + 2 * m)),
                          -(a2 + m) * (a2 + b2 + m) * x2 / ((a2 + 2 * m) * (a2 + 2 * m + 1))):
            d = 1.0 + numerator * d
            d = 1.0 / np.where(np.abs(d) < tiny, tiny, d)
            c = 1.0 + numerator / c
            c = np.where(np.abs(c) < tiny, tiny, c)
            f = f * c * d
        if np.all(np.abs(c * d - 1.0) < 1e-12):
            break
    value = np.where(x2 <= 0.0, 0.0, front * f)
    return np.where(swap, 1.0 - value, value)


# ---- Files ----

def write_exr(path, estimate: Estimate, channels=("R", "G", "B")) -> None:
    """Write an estimate as an EXR file: float32 channels ``R, G, B`` (the mean) and
    ``var.R, var.G, var.B`` (its variance), ``passes`` and ``spp`` in the header.

    Args:
        path: the file to write (its folder is created).
        estimate: the :class:`Estimate`; its channel count must match ``channels``.
        channels: names of the image's channels.
    """
    import OpenEXR

    if estimate.mean.shape[-1] != len(channels):
        raise ValueError(f"write_exr: {estimate.mean.shape[-1]} channels, names {channels}")
    pixels = {}
    for k, name in enumerate(channels):
        pixels[name] = np.ascontiguousarray(estimate.mean[..., k], dtype=np.float32)
        pixels[f"var.{name}"] = np.ascontiguousarray(estimate.var[..., k], dtype=np.float32)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage,
              "passes": int(estimate.passes), "spp": int(estimate.spp)}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with OpenEXR.File(header, pixels) as f:
        f.write(str(path))


def read_exr(path, channels=("R", "G", "B")) -> Estimate:
    """Read an estimate written by :func:`write_exr` (``var.*`` channels are required)."""
    import OpenEXR

    with OpenEXR.File(str(path), separate_channels=True) as f:
        header = dict(f.header())  # the file's own dict is emptied when the file closes
        pixels = {k: np.array(v.pixels, dtype=np.float64) for k, v in f.channels().items()}
    missing = [n for name in channels for n in (name, f"var.{name}") if n not in pixels]
    if missing:
        raise ValueError(f"{path}: missing channels {', '.join(missing)}")
    mean = np.stack([pixels[name] for name in channels], axis=-1)
    var = np.stack([pixels[f"var.{name}"] for name in channels], axis=-1)
    return Estimate(mean, var, int(header.get("passes", 2)), int(header.get("spp", 0)))


def write_error_images(name: str, a: Estimate, b: Estimate, comparison: Comparison,
                       directory=None) -> list:
    """Write ``<name>_a.exr``, ``<name>_b.exr`` (both estimates), ``<name>_diff.png``
    (``|a - b|``, scaled so that the mean of ``a`` is mid-grey) and ``<name>_z.png`` (``|z|``
    per pixel relative to the critical value, failing pixels red) into ``directory``.

    Returns:
        The paths written.
    """
    directory = Path(directory) if directory is not None else OUTPUT_DIR
    directory.mkdir(parents=True, exist_ok=True)
    paths = [directory / f"{name}_{suffix}" for suffix in ("a.exr", "b.exr", "diff.png",
                                                           "z.png")]
    write_exr(paths[0], a)
    write_exr(paths[1], b)
    diff = np.abs(a.mean - b.mean)
    scale = 0.5 / max(float(np.mean(np.abs(a.mean))), 1e-6)
    _write_png(paths[2], np.clip(diff * scale, 0.0, 1.0))
    critical = NormalDist().inv_cdf(1.0 - comparison.level / 2.0)
    zmax = np.max(np.abs(comparison.z), axis=-1) / critical
    z_image = np.repeat(np.clip(zmax, 0.0, 1.0)[..., None], 3, axis=-1)
    z_image[~comparison.pixel_pass] = (1.0, 0.0, 0.0)
    _write_png(paths[3], z_image)
    return paths


def _write_png(path, rgb: np.ndarray) -> None:
    """An ``(H, W, 3)`` array in [0, 1] as an 8-bit PNG (linear values, no sRGB curve)."""
    bitmap = mi.Bitmap(np.ascontiguousarray(rgb, dtype=np.float32),
                       mi.Bitmap.PixelFormat.RGB)
    bitmap.convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.UInt8, False).write(str(path))


# ---- Assertions ----

def assert_same(name: str, a: Estimate, b: Estimate, alpha: float = ALPHA) -> Comparison:
    """Assert that two estimates agree (:func:`compare`); on failure write error images
    (:func:`write_error_images`) and name them in the message.

    Returns:
        The :class:`Comparison` (so that callers can report the pass fraction).
    """
    comparison = compare(a, b, alpha)
    print(f"{name}: {comparison.summary()}")
    if not comparison.passed:
        paths = write_error_images(name, a, b, comparison)
        raise AssertionError(f"{name}: images differ: {comparison.summary()}; error images: "
                             f"{', '.join(str(p) for p in paths)}")
    return comparison
