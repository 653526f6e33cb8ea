"""Variant fixtures shared by the test files.

``variant_<name>`` selects one Mitsuba variant (skipping when it is not available);
``variants_<group>`` runs a test once per available variant of a group. Import ``mi_bezier``
first: it selects a working libLLVM before Dr.Jit starts, and registers the plugin in every
variant set later.
"""

import drjit as dr
import pytest

import mi_bezier  # noqa: F401  (before any mi.set_variant)
import mitsuba as mi

SINGLE = ("scalar_rgb", "llvm_ad_rgb")
GROUPS = {
    # The JIT variants a user can pick for the exact integrators (cuda skips without a GPU).
    "jit": ("llvm_ad_rgb", "llvm_ad_mono", "llvm_ad_spectral", "cuda_ad_rgb"),
    # One variant of each kind (scalar, llvm, cuda; rgb, mono, spectral) for the mesh backend.
    "all": ("scalar_rgb", "scalar_spectral", "llvm_ad_rgb", "llvm_ad_mono", "llvm_ad_spectral",
            "cuda_ad_rgb"),
}


def use_variant(name: str) -> str:
    """Set variant ``name``, or skip the calling test when it cannot run here."""
    if name not in mi.variants():
        pytest.skip(f"variant {name} is not available")
    backend = {"llvm": dr.JitBackend.LLVM, "cuda": dr.JitBackend.CUDA}.get(name.split("_")[0])
    if backend is not None and not dr.has_backend(backend):
        pytest.skip(f"variant {name}: the {backend.name} backend is not available")
    mi.set_variant(name)
    return name


def _single(name):
    @pytest.fixture
    def fixture():
        return use_variant(name)
    fixture.__doc__ = f"Run the test in variant {name}."
    return fixture


def _group(names):
    @pytest.fixture(params=names)
    def fixture(request):
        return use_variant(request.param)
    fixture.__doc__ = f"Run the test once in each of {', '.join(names)}."
    return fixture


for _name in SINGLE:
    globals()[f"variant_{_name}"] = _single(_name)
for _name, _names in GROUPS.items():
    globals()[f"variants_{_name}"] = _group(_names)
