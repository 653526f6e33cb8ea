"""`exact_aov` is a drop-in replacement for Mitsuba's `aov`: the same channel names, count and
order (in `aov_names()`, the returned tensor and the developed film), the same errors on bad
`aovs` strings, and the same values wherever the geometry is the same.

Truth: Mitsuba 3.9.1's own `aov`, run on the same scene with the same seed (so the same camera
rays), and Mitsuba's `rectangle` for a Bézier patch that is the same surface."""

import numpy as np
import pytest

import mi_bezier  # noqa: F401
import drjit as dr
import mitsuba as mi

from mi_bezier.plugin.shape import is_bezier
from test_integrators import bezier, orthographic

RES = 16

#: Every AOV type, alone, in groups and all at once; spaces as separators, a repeated name,
#: and a token with three pieces (aov.cpp warns and keeps the first two).
ALL_TYPES = ("albedo", "depth", "position", "uv", "geo_normal", "sh_normal", "dp_du", "dp_dv",
             "duv_dx", "duv_dy", "prim_index", "shape_index")
AOV_STRINGS = [
    "dd.y:depth,nn:sh_normal,uv:uv",
    "a:albedo,p:position,g:geo_normal",
    "u:dp_du v:dp_dv,x:duv_dx,y:duv_dy",
    "i:prim_index,s:shape_index",
    "x:depth,x:uv",
    "z:depth:extra",
    ",".join(f"c{k}:{kind}" for k, kind in enumerate(ALL_TYPES)),
]
STRING_IDS = AOV_STRINGS[:-1] + ["all_types"]


def nested(kind, case):
    """Nested integrators of an `aov` / `exact_aov` of kind ``kind``: none, one, two (in a
    non-alphabetical order, which Mitsuba keeps), or an AOV integrator of the same kind that
    itself nests a path tracer."""
    return {
        "none": {},
        "one": {"img": {"type": "path", "max_depth": 3}},
        "two": {"zz": {"type": "path", "max_depth": 3},
                "exact": {"type": "exact_path", "max_depth": 3}},
        "two_native": {"zz": {"type": "path", "max_depth": 3},
                       "dd": {"type": "direct"}},
        "aov": {"inner": {"type": kind, "aovs": "q:uv,w:depth",
                          "deep": {"type": "path", "max_depth": 2}}},
    }[case]


def channel_names(film):
    return [field.name for field in film.bitmap().struct_()]


def render(kind, scene, aovs, case="none", spp=1, seed=0):
    """Render with `aov` or `exact_aov`: the integrator, the image, the developed film's
    channel names and the film's values."""
    integrator = mi.load_dict({"type": kind, "aovs": aovs, **nested(kind, case)})
    image = np.array(mi.render(scene, integrator=integrator, spp=spp, seed=seed))
    film = scene.sensors()[0].film()
    return integrator, image, channel_names(film), np.array(film.bitmap())


@pytest.fixture
def mixed_scene(variant_llvm_ad_rgb):
    """A Bézier plane behind a Mitsuba sphere, lit by a constant environment."""
    return mi.load_dict({
        "type": "scene", "sensor": orthographic(RES),
        "plane": bezier("plane", bsdf={"type": "diffuse",
                                       "reflectance": {"type": "rgb", "value": [0.7, 0.4, 0.2]}}),
        "ball": {"type": "sphere", "center": [0.3, -0.2, 1.0], "radius": 0.4},
        "sky": {"type": "constant"}})


@pytest.fixture
def ordinary_scene(variant_llvm_ad_rgb):
    """Only Mitsuba's own shapes (a sphere in front of a tilted rectangle, different BSDFs),
    seen in perspective: `exact_aov` must see exactly what `aov` sees."""
    sensor = {"type": "perspective", "fov": 50,
              "to_world": mi.ScalarTransform4f().look_at([0.6, -1.2, 4.0], [0, 0, 0], [0, 1, 0]),
              "film": {"type": "hdrfilm", "width": 24, "height": 20, "rfilter": {"type": "box"}}}
    return mi.load_dict({
        "type": "scene", "sensor": sensor,
        "floor": {"type": "rectangle",
                  "to_world": mi.ScalarTransform4f().rotate([1, 0, 0], -20).scale(1.5),
                  "bsdf": {"type": "diffuse", "reflectance": {"type": "checkerboard"}}},
        "ball": {"type": "sphere", "center": [0.2, 0.1, 0.7], "radius": 0.5,
                 "bsdf": {"type": "diffuse",
                          "reflectance": {"type": "rgb", "value": [0.2, 0.5, 0.7]}}},
        "sky": {"type": "constant"}})


@pytest.mark.parametrize("case", ["none", "one", "two", "two_native", "aov"])
@pytest.mark.parametrize("aovs", AOV_STRINGS, ids=STRING_IDS)
def test01_same_names_as_aov(variant_llvm_ad_rgb, aovs, case):
    """`aov_names()` is Mitsuba's for every AOV string, with 0, 1 or 2 nested integrators
    (`path` and `exact_path`) or a nested AOV integrator."""
    names = [list(mi.load_dict({"type": kind, "aovs": aovs, **nested(kind, case)}).aov_names())
             for kind in ("aov", "exact_aov")]
    assert names[1] == names[0]


#: The renders of test02: every string alone, and all types with each kind of nesting. (Each
#: new combination compiles a kernel with the exact intersector, about a second or two.)
LAYOUTS = [(aovs, "none") for aovs in AOV_STRINGS] + [
    (AOV_STRINGS[-1], case) for case in ("one", "two_native", "aov")]
LAYOUT_IDS = [f"{label}-none" for label in STRING_IDS] + [
    f"all_types-{case}" for case in ("one", "two_native", "aov")]


@pytest.mark.parametrize("aovs,case", LAYOUTS, ids=LAYOUT_IDS)
def test02_same_layout_as_aov(mixed_scene, aovs, case):
    """On a Bézier plane behind a Mitsuba sphere, the returned tensor (the nested images,
    then the AOV channels) has `aov`'s shape, the developed film `aov`'s channels (`R, G, B`,
    then all of `aov_names()`), and nested path tracers give the same images in the same
    place."""
    native = render("aov", mixed_scene, aovs, case)
    exact = render("exact_aov", mixed_scene, aovs, case)
    names = list(native[0].aov_names())
    assert list(exact[0].aov_names()) == names
    assert exact[1].shape == native[1].shape
    assert exact[2] == native[2] == ["R", "G", "B"] + names
    if case in ("one", "two_native"):
        inner = native[1].shape[2] - (len(names) - 4 * len(nested("aov", case)))
        assert inner == 3 * len(nested("aov", case))
        np.testing.assert_allclose(exact[1][..., :inner], native[1][..., :inner],
                                   rtol=1e-6, atol=1e-7)


def test03_names_of_nested_aovs(variant_llvm_ad_rgb):
    """The documented naming: one-channel AOVs take a suffix (`.T`, `.I`), a nested
    integrator contributes `name.R, .G, .B, .A` first and then `name.<its AOVs>`."""
    integrator = mi.load_dict({"type": "exact_aov", "aovs": "dd.y:depth,i:prim_index",
                               "img": {"type": "exact_aov", "aovs": "n:sh_normal",
                                       "pt": {"type": "exact_path"}}})
    assert list(integrator.aov_names()) == [
        "img.R", "img.G", "img.B", "img.A", "img.pt.R", "img.pt.G", "img.pt.B", "img.pt.A",
        "img.n.X", "img.n.Y", "img.n.Z", "dd.y.T", "i.I"]


BAD = [
    ({"aovs": "d:nonsense"}, 'Invalid AOV type "nonsense"!'),
    ({"aovs": "d:Depth"}, 'Invalid AOV type "Depth"!'),                # case matters
    ({"aovs": "d:depth,n:curvature,u:uv"}, 'Invalid AOV type "curvature"!'),
    ({"aovs": "x:depth;y:uv"}, 'Invalid AOV type "depth;y"!'),          # ';' separates nothing
    ({"aovs": "x:nonsense,depth"}, 'Invalid AOV type "nonsense"!'),     # the first error wins
    ({}, 'Property "aovs" cannot be found!'),
    ({"aovs": 3}, 'The property "aovs" has the wrong type'),
    ({"aovs": "d:depth", "child": {"type": "sphere"}},
     "Child objects must be of type 'SamplingIntegrator'!"),
    ({"aovs": "d:depth", "max_depth": 3}, 'unreferenced property'),
]


@pytest.mark.parametrize("props,message", BAD, ids=[str(p) for p, _ in BAD])
def test04_bad_aovs_raise_as_in_aov(variant_llvm_ad_rgb, props, message):
    """Strings and properties that Mitsuba's `aov` rejects raise in `exact_aov` too, with
    Mitsuba's own message."""
    for kind in ("aov", "exact_aov"):
        with pytest.raises(RuntimeError) as error:
            mi.load_dict({"type": kind, **props})
        assert message in str(error.value), (kind, str(error.value))


@pytest.mark.parametrize("aovs", ["depth", "x:depth,depth", "x:", ":depth", "x:depth,::"])
def test05_tokens_without_type_raise(variant_llvm_ad_rgb, aovs):
    """A token with fewer than two non-empty `:` pieces makes 3.9.1's `aov` warn and then
    read past the end of its token list (a segmentation fault in practice, so `aov` is not
    run here): `exact_aov` raises instead, with the text of aov.cpp's warning."""
    with pytest.raises(RuntimeError, match="require <name>:<type> pair"):
        mi.load_dict({"type": "exact_aov", "aovs": aovs})


def test06_ordinary_shapes_same_values(ordinary_scene):
    """Without Bézier shapes the geometry is the same, so every channel agrees with `aov`
    pixel for pixel at the same seed (the same camera rays): all AOV types, two nested
    integrators (`path`, `exact_path`), and the film's contents after the render (whose
    `R, G, B` and nested channels come from the AOV pass). The box filter keeps each sample
    in its pixel and the rays are the same, so no silhouette pixel needs excluding; the
    values are bitwise equal in practice, the tolerance only allows float reassociation."""
    aovs = AOV_STRINGS[-1]
    native = render("aov", ordinary_scene, aovs, "two", spp=2, seed=7)
    exact = render("exact_aov", ordinary_scene, aovs, "two", spp=2, seed=7)
    names = (["zz.R", "zz.G", "zz.B", "exact.R", "exact.G", "exact.B"]
             + list(native[0].aov_names())[8:])
    assert native[1].shape[2] == len(names)
    hit = native[1][..., names.index("c1.T")] > 0
    assert 0.3 < hit.mean() < 1.0
    assert len(set(np.unique(native[1][..., names.index("c11.I")])) - {0.0}) >= 2
    for k, name in enumerate(names):
        np.testing.assert_allclose(exact[1][..., k], native[1][..., k], rtol=1e-6, atol=1e-6,
                                   err_msg=name)
    assert exact[2] == native[2]
    np.testing.assert_allclose(exact[3], native[3], rtol=1e-6, atol=1e-6)


def test07_nested_in_native_aov(ordinary_scene):
    """`exact_aov.sample()` called by Mitsuba's `aov` (as its nested integrator) returns the
    native layout: `aov{e: exact_aov{...}}` equals `aov{e: aov{...}}`."""
    aovs = "d:depth,n:geo_normal,a:albedo,i:prim_index"
    images = []
    for kind in ("aov", "exact_aov"):
        integrator = mi.load_dict({"type": "aov", "aovs": "uv:uv",
                                   "e": {"type": kind, "aovs": aovs,
                                         "pt": {"type": "path", "max_depth": 3}}})
        images.append(np.array(mi.render(ordinary_scene, integrator=integrator, spp=1,
                                         seed=2)))
    # e's own image (pt's 3 channels, then its 8 AOV channels), then the outer slice:
    # e.<its 12 names> and uv.U, uv.V.
    assert images[0].shape == images[1].shape == (20, 24, 3 + 8 + 12 + 2)
    np.testing.assert_allclose(images[1], images[0], rtol=1e-6, atol=1e-6)


def test08_develop_false_leaves_aovs_film(ordinary_scene):
    """`render(develop=False)` returns an empty tensor and leaves the AOV pass in the film,
    as `aov` does."""
    films = []
    for kind in ("aov", "exact_aov"):
        integrator = mi.load_dict({"type": kind, "aovs": "d:depth,s:shape_index",
                                   "img": {"type": "path", "max_depth": 2}})
        sensor = ordinary_scene.sensors()[0]
        result = integrator.render(ordinary_scene, sensor, seed=4, spp=1, develop=False)
        assert np.array(result).size == 0
        films.append((channel_names(sensor.film()), np.array(sensor.film().develop())))
    assert films[0][0] == films[1][0]
    np.testing.assert_allclose(films[1][1], films[0][1], rtol=1e-6, atol=1e-6)


def test09_patch_equals_rectangle(variant_llvm_ad_rgb):
    """A plane Bézier patch ``P[i][j] = (-1 + 2i/3, -1 + 2j/3, 0)`` is Mitsuba's `rectangle`:
    same points, `uv = ((x+1)/2, (y+1)/2)`, `∂S/∂u = (2, 0, 0)`, `∂S/∂v = (0, 2, 0)`, normal
    +z. Under the same transform and camera, `exact_aov` on the patch gives `aov`'s values
    on the rectangle to float precision, hits included (rays are the same; the rectangle's
    silhouette is its exact boundary too). Only `prim_index` differs by design: 3.9.1's
    rectangle reports which of its two triangles was hit, the patch its patch index 0."""
    T = mi.ScalarTransform4f().translate([0.1, -0.2, 0.3]).rotate([1, 1, 0], 25)
    g = np.linspace(-1.0, 1.0, 4)
    P = np.stack(list(np.meshgrid(g, g, indexing="ij")) + [np.zeros((4, 4))], -1)
    sensor = {"type": "perspective", "fov": 40,
              "to_world": mi.ScalarTransform4f().look_at([0.5, -1.0, 4.0], [0, 0, 0], [0, 1, 0]),
              "film": {"type": "hdrfilm", "width": 32, "height": 32, "rfilter": {"type": "box"}}}
    shapes = {"rectangle": {"type": "rectangle", "to_world": T},
              "patch": {"type": "bezier", "to_world": T,
                        "control_points": mi.TensorXf(P[None].astype(np.float32))}}
    aovs = "d:depth,p:position,n:geo_normal,s:sh_normal,uv:uv,u:dp_du,v:dp_dv,x:duv_dx," \
           "y:duv_dy,i:prim_index"
    # Float32 tolerances per channel (the scene spans ~5 units; unit normals; uv in [0, 1]).
    atol = {"d": 1e-5, "p": 1e-5, "n": 1e-6, "s": 1e-6, "uv": 1e-6, "u": 4e-6, "v": 4e-6,
            "x": 2e-6, "y": 2e-6}
    images = {}
    for kind, shape in (("aov", "rectangle"), ("exact_aov", "patch")):
        scene = mi.load_dict({"type": "scene", "sensor": sensor, "s": shapes[shape]})
        images[kind] = np.array(mi.render(scene, integrator=mi.load_dict(
            {"type": kind, "aovs": aovs}), spp=1, seed=5))
    names = list(mi.load_dict({"type": "aov", "aovs": aovs}).aov_names())
    native, exact = images["aov"], images["exact_aov"]
    hit = native[..., 0] > 0
    assert 0.3 < hit.mean() < 0.9, "the patch's silhouette should be in the picture"
    assert np.array_equal(exact[..., 0] > 0, hit)
    for k, name in enumerate(names):
        prefix = name.rsplit(".", 1)[0]
        if prefix == "i":
            continue
        np.testing.assert_allclose(exact[..., k], native[..., k], rtol=0, atol=atol[prefix],
                                   err_msg=name)
    prim = names.index("i.I")
    assert np.all(exact[..., prim] == 0.0)
    assert set(np.unique(native[hit, prim])) == {0.0, 1.0}


def test10_bezier_values_where_aov_sees_triangles(mixed_scene):
    """On the mixed scene the values differ from `aov` only on the Bézier shape: on the
    sphere (pixels where both integrators see it) every geometric channel agrees; on the
    patch `prim_index` is the patch (0, where `aov` reports triangles) and `uv` the patch's
    own, in [0, 1]²."""
    aovs = "d:depth,p:position,n:geo_normal,uv:uv,i:prim_index,s:shape_index"
    native = render("aov", mixed_scene, aovs, spp=1, seed=1)[1]
    exact = render("exact_aov", mixed_scene, aovs, spp=1, seed=1)[1]
    ball = [shape for shape in mixed_scene.shapes() if not is_bezier(shape)][0]
    ball_id = float(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(ball))[0])
    assert set(np.unique(exact[..., -1][exact[..., 0] > 0])) - {ball_id}, "no Bézier pixels"
    on_ball = (exact[..., -1] == ball_id) & (native[..., -1] == ball_id)
    assert on_ball.mean() > 0.05
    np.testing.assert_allclose(exact[on_ball][:, :-1], native[on_ball][:, :-1], rtol=1e-6,
                               atol=1e-6)
    on_patch = (exact[..., 0] > 0) & (exact[..., -1] != ball_id)
    assert on_patch.mean() > 0.3
    assert np.all(exact[on_patch][:, 9] == 0.0)
    uv = exact[on_patch][:, 7:9]
    assert np.all((uv >= 0.0) & (uv <= 1.0))


def test11_sample_called_directly(mixed_scene):
    """`sample()` returns the native layout (nested RGBA, nested AOVs, own AOVs; the first
    nested integrator's radiance and mask) and, without a nested integrator, the hit mask
    (where `aov` returns false) with zeros in every channel on misses."""
    sensor = mixed_scene.sensors()[0]
    x, y = np.meshgrid(np.linspace(0.02, 0.98, 24), np.linspace(0.02, 0.98, 24))
    ray, _ = sensor.sample_ray_differential(0.0, 0.5, mi.Point2f(x.ravel(), y.ravel()),
                                            mi.Point2f(0.5, 0.5))
    sampler = sensor.sampler().clone()
    sampler.seed(0, 24 * 24)
    integrator = mi.load_dict({"type": "exact_aov", "aovs": "d:depth,p:position"})
    L, valid, channels = integrator.sample(mixed_scene, sampler, ray)
    dr.eval(valid, channels)  # one kernel
    depth, valid = np.array(channels[0]), np.array(valid)
    assert len(channels) == 4 and valid.shape == depth.shape
    assert 0.2 < valid.mean() < 1.0
    assert np.array_equal(valid, depth > 0)
    assert np.all(np.array(channels[1:])[:, ~valid] == 0.0)

    nested_one = mi.load_dict({"type": "exact_aov", "aovs": "d:depth",
                               "img": {"type": "exact_aov", "aovs": "u:uv",
                                       "pt": {"type": "path", "max_depth": 2}}})
    L, valid, channels = nested_one.sample(mixed_scene, sampler, ray)
    dr.eval(valid, channels)
    assert len(channels) == len(nested_one.aov_names()) == 4 + 4 + 2 + 1
    assert np.array_equal(np.array(channels[3]), np.where(np.array(valid), 1.0, 0.0))
    np.testing.assert_array_equal(np.array(channels[-1]), depth)
