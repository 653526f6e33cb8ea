"""The ``exact_aov`` integrator: Mitsuba's ``aov`` with Bézier shapes intersected exactly."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from ...exact.kernel import STATISTICS
from ..variants import variant_class
from .geometry import ExactGeometry, base_render

#: Channels per AOV type, in the order ``aov.cpp`` writes them (its names come from Mitsuba).
AOV_WIDTHS = {
    "albedo": 3, "depth": 1, "position": 3, "uv": 2, "geo_normal": 3, "sh_normal": 3,
    "dp_du": 3, "dp_dv": 3, "duv_dx": 2, "duv_dy": 2, "prim_index": 1, "shape_index": 1,
}

#: Extra AOV types (not in ``aov``): per-pixel counts of the exact traversal of the camera
#: ray, named ``exact_<statistic>`` after :data:`~mi_bezier.exact.kernel.STATISTICS`; one
#: channel ``name.I`` each.
STATISTIC_TYPES = {f"exact_{name}": name for name in STATISTICS}

#: The channels an inner integrator's colour takes (``name.R, .G, .B, .A``).
RGBA = 4

#: The prefix Mitsuba's parser puts before the private ``aov``'s own error message.
_NATIVE_PREFIX = 'plugin of type "aov": '


class ExactAOVIntegratorBase:
    r"""
    Exact AOV integrator (:monosp:`exact_aov`)
    ------------------------------------------

    .. pluginparameters::

     * - aovs
       - |string|
       - List of :monosp:`<name>:<type>` pairs denoting the enabled AOVs, separated by commas
         or spaces, e.g. ``"dd.y:depth,nn:sh_normal"``, exactly as for Mitsuba's ``aov``.
     * - (Nested plugin)
       - :paramtype:`integrator`
       - Sub-integrators (can have more than one) which will be sampled along the AOV
         integrator, e.g. ``exact_path``. Their respective output will be put into distinct
         images.

    A drop-in replacement for Mitsuba's ``aov`` integrator in which every ``bezier`` shape is
    intersected with its exact subdivision + Newton routine instead of its triangles (other
    shapes are intersected as usual, see
    :class:`~mi_bezier.plugin.integrators.geometry.ExactGeometry`). Everything else is
    Mitsuba's: the AOV types (``albedo``, ``depth``, ``position``, ``uv``, ``geo_normal``,
    ``sh_normal``, ``dp_du``, ``dp_dv``, ``duv_dx``, ``duv_dy``, ``prim_index``,
    ``shape_index``), the channel names (``name.T`` for ``depth``, ``name.X/.Y/.Z`` for
    vectors, ``name.U/.V``, ``name.I`` for indices, ``name.R/.G/.B`` for ``albedo``), the
    warnings and the errors (the string is parsed by a private ``aov`` built from the same
    properties), and the image layout: each nested integrator contributes
    ``inner.R, .G, .B, .A`` and its own AOVs as ``inner.<aov>``; ``render()`` returns the
    nested integrators' own images, in order, followed by the AOV channels (without a nested
    integrator, only the AOV channels).

    On a ``bezier`` shape, ``depth`` is the exact distance along the ray, ``position``,
    ``geo_normal``, ``dp_du`` and ``dp_dv`` come from the patch at the exact hit, ``uv`` is
    the patch's own ``(u, v)`` and ``prim_index`` the patch index (``aov`` reports the
    triangle's). ``sh_normal`` is the interaction's shading normal: Mitsuba 3.9.1 does not
    expose ``BSDF::sh_frame`` to Python, so normal and bump maps do not perturb it here (they
    do in ``aov``). Misses give zeros in every AOV channel, as in ``aov``.

    Beyond ``aov``'s types, ``exact_steps``, ``exact_nodes``, ``exact_leaves``,
    ``exact_newton`` and ``exact_splits`` give, per pixel, the exact traversal's counts for
    the camera ray (descent iterations, box-tree nodes visited, leaf steps, leaf steps that ran
    Newton, leaves split because a single root could not be proven): heat maps of where the
    exact backend spends its time. One channel each, ``name.I``. Without a nested
    integrator, ``sample()`` returns the hit mask as its validity mask (``aov`` returns false
    there, which only shows in an alpha channel or a parent's ``name.A``). JIT variants only.

    .. tabs::
        .. code-tab:: xml

            <integrator type="exact_aov">
                <string name="aovs" value="dd.y:depth,nn:sh_normal"/>
                <integrator type="exact_path" name="my_image"/>
            </integrator>

        .. code-tab:: python

            'type': 'exact_aov',
            'aovs': 'dd.y:depth,nn:sh_normal',
            'my_image': {'type': 'exact_path'}
    """

    def __init__(self, props):
        mi.SamplingIntegrator.__init__(self, props)
        children = [(key, props[key]) for key in props.keys()
                    if props.type(key) in (mi.Properties.Type.Object,
                                           mi.Properties.Type.ResolvedReference)]
        spec = {"type": "aov", **dict(children)}
        if "aovs" in props:
            spec["aovs"] = props["aovs"]
        # The traversal-statistics types are this integrator's own: aov.cpp parses the rest.
        own = []
        if isinstance(spec.get("aovs"), str):
            tokens = [t for t in spec["aovs"].replace(" ", ",").split(",") if t]
            own = [t.split(":")[1] in STATISTIC_TYPES for t in tokens if t.count(":") == 1]
            spec["aovs"] = ",".join(t for t in tokens
                                    if not (t.count(":") == 1 and
                                            t.split(":")[1] in STATISTIC_TYPES))
        # aov.cpp reads past the end of a token without a type (it crashes): refuse such a
        # string first, unless aov.cpp rejects the properties before it parses the string.
        if isinstance(spec.get("aovs"), str) and all(
                isinstance(child, mi.SamplingIntegrator) for _, child in children):
            _check_tokens(spec["aovs"])

        #: Mitsuba's own ``aov`` for the same properties: it parses, warns, raises and names.
        self._aov = _load_native(spec)
        #: ``(name, integrator)`` of the nested integrators, in Mitsuba's order.
        self.integrators = children
        #: The AOV types, in order (``aov.cpp`` has accepted the string).
        self.aov_types = [item[1] for item in _tokens(spec["aovs"])]
        self._in_base_render = False
        width = (RGBA * len(children) + sum(len(i.aov_names()) for _, i in children)
                 + sum(AOV_WIDTHS[kind] for kind in self.aov_types))
        assert width == len(self._aov.aov_names()), "out of step with aov.cpp"
        self._names = list(self._aov.aov_names())
        if any(own):
            # Insert the statistics where their tokens stood among the AOVs.
            items = _tokens(props["aovs"])
            head, rest = self._names[:width - sum(AOV_WIDTHS[k] for k in self.aov_types)], \
                self._names[width - sum(AOV_WIDTHS[k] for k in self.aov_types):]
            names, types = [], []
            for name, kind in ((item[0], item[1]) for item in items):
                if kind in STATISTIC_TYPES:
                    names.append(f"{name}.I")
                else:
                    names += rest[:AOV_WIDTHS[kind]]
                    rest = rest[AOV_WIDTHS[kind]:]
                types.append(kind)
            self._names, self.aov_types = head + names, types

    def aov_names(self):
        return list(self._names)

    def render(self, scene, sensor=0, seed=0, spp=0, develop=True, evaluate=True):
        if self._in_base_render:   # the base call below, re-entering (see base_render)
            return base_render(self, scene, sensor, seed, spp, develop, evaluate)
        if isinstance(sensor, int):
            sensor = scene.sensors()[sensor]

        # ---- The nested integrators' own images, as aov.cpp renders them ----
        images = [integrator.render(scene, sensor, seed, spp, develop, evaluate)
                  for _, integrator in self.integrators]

        # ---- The AOV pass (all of aov_names(), the nested integrators sampled too, so
        #      the film holds what aov's film holds) ----
        image = base_render(self, scene, sensor, seed, spp, develop, evaluate)
        if not develop:
            return mi.TensorXf()

        # ---- Merge: the nested images, then the last channels of the AOV pass ----
        count = len(self.aov_names()) - RGBA * len(self.integrators)
        if count > 0:  # (aov.cpp fails on count == 0; here the nested images remain)
            images.append(image[:, :, image.shape[2] - count:])
        if not images:
            return mi.TensorXf(dr.zeros(mi.Float, 0), (image.shape[0], image.shape[1], 0))
        return images[0] if len(images) == 1 else dr.concat(images, axis=2)

    def sample(self, scene, sampler, ray, medium=None, active=True):
        active = mi.Bool(active)
        stats = {} if any(kind in STATISTIC_TYPES for kind in self.aov_types) else None
        si = ExactGeometry.of(scene).ray_intersect(ray, active, stats)
        hit = si.is_valid()
        si = dr.select(hit, si, dr.zeros(mi.SurfaceInteraction3f))  # misses: all zeros
        valid = active & hit

        # ---- Nested integrators: L and mask of the first; RGBA, then their AOVs ----
        # (Without one, the mask is where a surface was hit; aov.cpp returns false.)
        L, mask = mi.Spectrum(0.0), mi.Bool(valid)
        rgba, inner_aovs = [], []
        for index, (_, integrator) in enumerate(self.integrators):
            inner_L, inner_mask, aovs = integrator.sample(scene, sampler, ray, medium, active)
            dr.disable_grad(inner_L)
            rgb = _to_color(inner_L, ray, active)
            rgba += [rgb.x, rgb.y, rgb.z, dr.select(inner_mask, mi.Float(1.0), 0.0)]
            inner_aovs += list(aovs)
            if index == 0:
                L, mask = inner_L, mi.Bool(inner_mask)

        # ---- This integrator's AOVs, from the exact interaction ----
        channels = []
        for kind in self.aov_types:
            if kind == "albedo":
                bsdf = si.bsdf(ray)
                rgb = dr.select(valid, _to_color(bsdf.eval_diffuse_reflectance(si, valid),
                                                 ray, valid), 0.0)
                channels += [rgb.x, rgb.y, rgb.z]
            elif kind == "depth":
                channels.append(dr.select(hit, si.t, 0.0))
            elif kind == "position":
                channels += [si.p.x, si.p.y, si.p.z]
            elif kind == "uv":
                channels += [si.uv.x, si.uv.y]
            elif kind == "geo_normal":
                channels += [si.n.x, si.n.y, si.n.z]
            elif kind == "sh_normal":
                # aov.cpp asks the BSDF (``bsdf->sh_frame(si)``, which normal and bump maps
                # perturb); 3.9.1's Python API lacks that method, so the interaction's frame.
                n = dr.select(valid, si.sh_frame.n, 0.0)
                channels += [n.x, n.y, n.z]
            elif kind == "dp_du":
                channels += [si.dp_du.x, si.dp_du.y, si.dp_du.z]
            elif kind == "dp_dv":
                channels += [si.dp_dv.x, si.dp_dv.y, si.dp_dv.z]
            elif kind in ("duv_dx", "duv_dy"):
                si.compute_uv_partials(ray)
                duv = si.duv_dx if kind == "duv_dx" else si.duv_dy
                channels += [duv.x, duv.y]
            elif kind == "prim_index":
                channels.append(mi.Float(si.prim_index))
            elif kind in STATISTIC_TYPES:
                channels.append(mi.Float(stats[STATISTIC_TYPES[kind]]))
            else:  # shape_index: the shape's registry id, as aov.cpp's JIT branch
                channels.append(mi.Float(dr.reinterpret_array(mi.UInt32, si.shape)))
        return L, mask, rgba + inner_aovs + channels

    def traverse(self, callback):
        for index, (_, integrator) in enumerate(self.integrators):
            callback.put(f"integrator_{index}", integrator, mi.ParamFlags.Differentiable)

    def to_string(self):
        inner = ",\n".join(f"    {name}: {integrator}" for name, integrator in self.integrators)
        return (f"ExactAOVIntegrator[\n  aovs = {self.aov_names()},\n"
                f"  integrators = [\n{inner}\n  ]\n]")


def _tokens(aovs: str) -> list:
    """``aovs`` split as ``aov.cpp`` splits it: tokens between commas and spaces, each cut at
    its colons (empty pieces dropped, as ``string::tokenize`` does)."""
    items = []
    for token in aovs.replace(" ", ",").split(","):
        if token:
            items.append([piece for piece in token.split(":") if piece])
    return items


def _check_tokens(aovs: str) -> None:
    """Raise where ``aov.cpp`` would read a missing ``<type>`` (it warns, then crashes): a
    token with fewer than two non-empty pieces, unless an invalid type before it stops the
    parse first."""
    for token, item in zip([t for t in aovs.replace(" ", ",").split(",") if t], _tokens(aovs)):
        if len(item) < 2:
            raise RuntimeError(f'[ExactAOVIntegrator] Invalid AOV specification "{token}": '
                               "require <name>:<type> pair")
        if item[1] not in AOV_WIDTHS:
            return  # aov.cpp throws "Invalid AOV type" here


def _load_native(spec: dict):
    """``mi.load_dict(spec)``, its errors without the parser's prefix for the inner plugin
    (the outer ``exact_aov`` load adds its own)."""
    try:
        return mi.load_dict(spec)
    except RuntimeError as error:
        message = str(error)
        if _NATIVE_PREFIX in message:
            raise RuntimeError(message.split(_NATIVE_PREFIX, 1)[1]) from None
        raise


def _to_color(spectrum, ray, active):
    """A spectrum as ``mi.Color3f``, as ``aov.cpp``'s ``spectrum_to_color3f``: the value in
    RGB, broadcast in mono, the sRGB of a sensor's ``sample_rgb_spectrum`` estimate in
    spectral variants."""
    value = mi.unpolarized_spectrum(spectrum)
    if mi.is_monochromatic:
        return mi.Color3f(value[0])
    if mi.is_rgb:
        return mi.Color3f(value)
    pdf = mi.pdf_rgb_spectrum(ray.wavelengths)
    value *= dr.select(pdf != 0.0, dr.rcp(pdf), 0.0)
    return mi.spectrum_to_srgb(value, ray.wavelengths, active)


def register():
    cls = variant_class("ExactAOVIntegrator", ExactAOVIntegratorBase, "SamplingIntegrator")
    mi.register_integrator("exact_aov", lambda props: cls(props))
