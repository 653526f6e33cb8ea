"""The ``exact_aov`` integrator: geometric AOVs with Bézier shapes intersected exactly."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from .common import ExactGeometry, make_class

#: AOV types and their channel suffixes, as in Mitsuba's ``aov`` integrator.
AOV_CHANNELS = {
    "depth": [""],
    "position": [".X", ".Y", ".Z"],
    "geo_normal": [".X", ".Y", ".Z"],
    "sh_normal": [".X", ".Y", ".Z"],
    "uv": [".U", ".V"],
    "prim_index": [""],
}


class ExactAOVIntegratorBase:
    r"""
    Exact AOV integrator (:monosp:`exact_aov`)
    ------------------------------------------

    .. pluginparameters::

     * - aovs
       - |string|
       - Comma-separated ``name:type`` pairs, with Mitsuba's ``aov`` syntax, e.g.
         ``"dd.y:depth,nn:sh_normal,uv:uv"``. Types: ``depth``, ``position``,
         ``geo_normal``, ``sh_normal``, ``uv``, ``prim_index``.
     * - (nested integrator)
       - |integrator|
       - Optional: an integrator whose image fills the colour channels (e.g.
         ``exact_path``); without one they are zero.

    The geometry comes from the exact intersection of every ``bezier`` shape (other shapes are
    intersected as usual): ``depth`` is the distance along the ray, ``uv`` and
    ``prim_index`` are the patch's own ``(u, v)`` and the patch index.
    """

    def __init__(self, props):
        mi.SamplingIntegrator.__init__(self, props)
        self.aovs = []
        for item in props.get("aovs", "").split(","):
            if not item.strip():
                continue
            name, _, kind = item.strip().partition(":")
            if kind not in AOV_CHANNELS or not name:
                raise ValueError(f"exact_aov: invalid AOV '{item.strip()}' (expected name:type "
                                 f"with type one of {', '.join(AOV_CHANNELS)})")
            self.aovs.append((name, kind))
        self.inner = None
        for key in props.keys():
            value = props[key]
            if isinstance(value, mi.Integrator):
                self.inner = value
        if not self.aovs:
            raise ValueError("exact_aov: no AOVs requested (parameter 'aovs')")

    def aov_names(self):
        names = [name + suffix for name, kind in self.aovs for suffix in AOV_CHANNELS[kind]]
        return names + (list(self.inner.aov_names()) if self.inner is not None else [])

    def sample(self, scene, sampler, ray, medium=None, active=True):
        active = mi.Bool(active)
        si = ExactGeometry.of(scene).ray_intersect(ray, active)
        valid = si.is_valid()
        channels = []
        for _, kind in self.aovs:
            if kind == "depth":
                channels.append(dr.select(valid, si.t, 0.0))
            elif kind == "position":
                channels += list(dr.select(valid, si.p, 0.0))
            elif kind == "geo_normal":
                channels += list(dr.select(valid, si.n, 0.0))
            elif kind == "sh_normal":
                channels += list(dr.select(valid, si.sh_frame.n, 0.0))
            elif kind == "uv":
                channels += list(dr.select(valid, si.uv, 0.0))
            else:
                channels.append(dr.select(valid, mi.Float(si.prim_index), 0.0))
        if self.inner is not None:
            L, inner_valid, inner_aovs = self.inner.sample(scene, sampler, ray, medium, active)
            return L, inner_valid, channels + list(inner_aovs)
        return mi.Spectrum(0.0), valid, channels

    def to_string(self):
        return f"ExactAOVIntegrator[aovs={self.aovs}]"


def register():
    cls = make_class("ExactAOVIntegrator", ExactAOVIntegratorBase, mi.SamplingIntegrator)
    mi.register_integrator("exact_aov", lambda props: cls(props))
