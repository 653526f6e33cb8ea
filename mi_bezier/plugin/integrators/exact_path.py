"""The ``exact_path`` integrator: path tracing with Bézier shapes intersected exactly."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from ...core.errors import InputError
from ..variants import variant_class
from .geometry import ExactGeometry, base_render, mis_weight


class ExactPathIntegratorBase:
    r"""
    Exact path tracer (:monosp:`exact_path`)
    ----------------------------------------

    .. pluginparameters::

     * - max_depth
       - |int|
       - Longest path depth (-1: unbounded; 0: nothing, not even emitters; 1: only directly
         visible emitters). (Default: -1)
     * - rr_depth
       - |int|
       - Depth from which Russian roulette may end paths. (Default: 5)
     * - hide_emitters
       - |bool|
       - Hide directly visible emitters. (Default: false)

    Unidirectional path tracing with emitter sampling, BSDF sampling and multiple importance
    sampling (balance heuristic), like Mitsuba's ``path`` and with its parameters, except that
    every ``bezier`` shape is intersected with its exact subdivision + Newton routine instead
    of its triangles (see :class:`~mi_bezier.plugin.integrators.geometry.ExactGeometry`); other shapes
    are intersected as usual. Surfaces only: media are not traced. JIT variants only.
    """

    def __init__(self, props):
        mi.SamplingIntegrator.__init__(self, props)
        self.max_depth = props.get("max_depth", -1)
        self.rr_depth = props.get("rr_depth", 5)
        self.hide_emitters = props.get("hide_emitters", False)
        if self.max_depth < -1 or self.rr_depth <= 0:
            raise InputError("exact_path: max_depth must be >= -1 and rr_depth > 0")
        # Mitsuba's convention: -1 means no limit.
        self.max_depth = 0xFFFFFFFF if self.max_depth == -1 else self.max_depth

    def render(self, scene, sensor=0, seed=0, spp=0, develop=True, evaluate=True):
        """Mitsuba's render, after building the scene's exact geometry."""
        return base_render(self, scene, sensor, seed, spp, develop, evaluate)

    @dr.syntax
    def sample(self, scene, sampler, ray, medium=None, active=True):
        if dr.hint(self.max_depth == 0, mode="scalar"):
            # As Mitsuba's ``path``: no path at all, not even a directly visible emitter.
            return mi.Spectrum(0.0), mi.Bool(False), []
        geometry = ExactGeometry.of(scene)
        bsdf_ctx = mi.BSDFContext()

        ray = mi.Ray3f(ray)
        active = mi.Bool(active)
        depth = mi.UInt32(0)
        L = mi.Spectrum(0.0)
        beta = mi.Spectrum(1.0)
        eta = mi.Float(1.0)
        valid_ray = mi.Bool(False)
        prev_si = dr.zeros(mi.Interaction3f)
        prev_bsdf_pdf = mi.Float(1.0)
        prev_bsdf_delta = mi.Bool(True)
        hide_emitters = mi.Bool(self.hide_emitters)
        max_depth = mi.UInt32(self.max_depth)
        rr_depth = mi.UInt32(self.rr_depth)

        while dr.hint(active, label="Exact path tracer"):
            si = geometry.ray_intersect(ray, active)

            # ---- Emission of what the ray hit (MIS against emitter sampling) ----
            ds = mi.DirectionSample3f(scene, si=si, ref=prev_si)
            em_pdf = geometry.emitters.pdf_direction(prev_si, si, ds, ~prev_bsdf_delta)
            mis_bsdf = mis_weight(prev_bsdf_pdf, em_pdf)
            visible = active & ~(hide_emitters & (depth == 0))
            L += dr.select(visible, beta * mis_bsdf * ds.emitter.eval(si, visible), 0.0)

            valid_ray |= active & si.is_valid()
            active &= si.is_valid() & (depth + 1 < max_depth)
            bsdf = si.bsdf(ray)

            # ---- Emitter sampling (Bézier emitters on their exact surface), exact visibility ----
            active_em = active & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
            ds, em_weight = geometry.emitters.sample_direction(si, sampler.next_2d(), active_em)
            active_em &= ds.pdf != 0.0
            occluded = geometry.ray_test(si.spawn_ray_to(ds.p), active_em)
            active_em &= ~occluded
            wo = si.to_local(ds.d)

            # ---- BSDF value and pdf towards the emitter sample, and a BSDF sample (one
            # call, as Mitsuba's ``path``) ----
            bsdf_value_em, bsdf_pdf_em, bsdf_sample, bsdf_weight = bsdf.eval_pdf_sample(
                bsdf_ctx, si, wo, sampler.next_1d(), sampler.next_2d(), active)
            mis_em = dr.select(ds.delta, 1.0, mis_weight(ds.pdf, bsdf_pdf_em))
            L += dr.select(active_em, beta * mis_em * bsdf_value_em * em_weight, 0.0)

            ray = si.spawn_ray(si.to_world(bsdf_sample.wo))
            beta *= bsdf_weight
            eta *= bsdf_sample.eta
            # What the next bounce needs of this vertex (an Interaction3f, not the whole
            # record: a smaller loop state).
            prev_si = dr.detach(mi.Interaction3f(si), True)
            prev_bsdf_pdf = bsdf_sample.pdf
            prev_bsdf_delta = mi.has_flag(bsdf_sample.sampled_type, mi.BSDFFlags.Delta)

            # ---- Russian roulette ----
            beta_max = dr.max(mi.unpolarized_spectrum(beta))
            active &= beta_max != 0.0
            rr_prob = dr.minimum(beta_max * dr.square(eta), 0.95)
            rr_active = depth >= rr_depth
            beta = dr.select(rr_active, beta * dr.rcp(rr_prob), beta)
            active &= ~rr_active | (sampler.next_1d() < rr_prob)
            depth += 1

        valid = valid_ray | (~hide_emitters & (scene.environment() is not None))
        return L, valid, []

    def aov_names(self):
        return []

    def to_string(self):
        return f"ExactPathIntegrator[max_depth={self.max_depth}, rr_depth={self.rr_depth}]"


def register():
    cls = variant_class("ExactPathIntegrator", ExactPathIntegratorBase, "SamplingIntegrator")
    mi.register_integrator("exact_path", lambda props: cls(props))
