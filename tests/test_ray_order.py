"""Tests of the ray order of evaluated exact queries (:mod:`mi_bezier.exact.ray_order`).

Reordering must never change an answer: the replayed, reordered queries are compared bit for
bit with the lazily traced ones (which run in the caller's order), and the order must be a
stable sort of the cell keys.
"""

import numpy as np
import pytest

import mi_bezier  # noqa: F401  (selects a working libLLVM before Mitsuba starts)
import drjit as dr
import mitsuba as mi

from mi_bezier import load_bpt
from mi_bezier.exact import ExactIntersector, kernel, ray_order
from mi_bezier.exact.build import COARSE_FLATNESS, NEWTON_FLATNESS
from test_intersect import _rays_in_jit_memory as jit_rays
from mi_bezier.models import teapot_path

TEAPOT = teapot_path()  # the Newell teapot shipped in the package
COUNT = 2 * ray_order.MIN_RAYS


@pytest.fixture(scope="module", autouse=True)
def variant_llvm_ad_rgb():
    mi.set_variant("llvm_ad_rgb")
    yield


def random_rays(cp, count, seed):
    """Rays from random points around the model in random directions (incoherent)."""
    rng = np.random.default_rng(seed)
    lo, hi = cp.reshape(-1, 3).min(0), cp.reshape(-1, 3).max(0)
    pad = 0.5 * (hi - lo)
    o = lo - pad + rng.random((count, 3)) * (hi - lo + 2 * pad)
    d = rng.normal(size=(count, 3))
    return o, d


def camera_rows(cp, side):
    """A pinhole camera's rays in row order (coherent)."""
    lo, hi = cp.reshape(-1, 3).min(0), cp.reshape(-1, 3).max(0)
    eye = 0.5 * (lo + hi) + np.array([0.0, -3.0, 1.0]) * np.linalg.norm(hi - lo)
    s = np.linspace(-0.3, 0.3, side)
    x, z = np.meshgrid(s, s)
    target = 0.5 * (lo + hi) + np.stack([x.ravel(), np.zeros(side * side), z.ravel()], 1) * \
        np.linalg.norm(hi - lo)
    return np.broadcast_to(eye, target.shape).copy(), target - eye


def types():
    return kernel.Types(dr.JitBackend.LLVM)


def test01_order_is_a_stable_sort_of_the_keys():
    """The permutation holds every ray once, its keys ascend, rays of one key keep their
    order, and inactive rays come last."""
    T = types()
    o, d = random_rays(load_bpt(TEAPOT), COUNT, 1)
    ray = jit_rays(o, d)
    active = T.Bool(np.random.default_rng(2).random(COUNT) > 0.1)
    o3, d3 = T.Array3f(ray.o), T.Array3f(ray.d)
    order = ray_order.coherent_order(T, o3, d3, active)
    assert order is not None
    order = order.numpy()
    np.testing.assert_array_equal(np.sort(order), np.arange(COUNT))
    keys = ray_order.cell_keys(T, o3, d3, active).numpy()[order]
    assert np.all(np.diff(keys.astype(np.int64)) >= 0)
    same = np.diff(keys) == 0
    assert np.all(np.diff(order.astype(np.int64))[same] > 0)       # stable
    inactive = ~active.numpy()[order]
    assert inactive.any() and np.all(inactive[np.argmax(inactive):])
    # Neighbours in the new order are nearer in origin and direction than in the old one.
    unit = d / np.linalg.norm(d, axis=1, keepdims=True)
    for a, name in ((o, "origin"), (unit, "direction")):
        before = np.linalg.norm(np.diff(a, axis=0), axis=1).mean()
        after = np.linalg.norm(np.diff(a[order], axis=0), axis=1).mean()
        assert after < 0.5 * before, name


def test02_grouped_or_few_rays_keep_their_order():
    """A camera's rays in row order, and fewer rays than ``MIN_RAYS``, are not reordered."""
    T = types()
    cp = load_bpt(TEAPOT)
    ray = jit_rays(*camera_rows(cp, 256))
    on = dr.full(T.Bool, True, 256 * 256)
    assert ray_order.coherent_order(T, T.Array3f(ray.o), T.Array3f(ray.d), on) is None
    few = jit_rays(*random_rays(cp, ray_order.MIN_RAYS - 1, 3))
    assert ray_order.coherent_order(T, T.Array3f(few.o), T.Array3f(few.d),
                                    dr.full(T.Bool, True, ray_order.MIN_RAYS - 1)) is None
    o, d = random_rays(cp, COUNT, 4)
    many = jit_rays(o, d)
    assert ray_order.coherent_order(T, T.Array3f(many.o), T.Array3f(many.d),
                                    dr.full(T.Bool, True, COUNT)) is not None


@pytest.mark.parametrize("leaf_flatness", [NEWTON_FLATNESS, COARSE_FLATNESS],
                         ids=["fine", "coarse"])
def test03_reordered_queries_answer_as_traced(leaf_flatness):
    """Incoherent rays, reordered for the replayed query, get the lazily traced answers and
    statistics bit for bit, in their own order; shadow queries too."""
    cp = load_bpt(TEAPOT)
    X = ExactIntersector(cp, leaf_flatness=leaf_flatness)
    o, d = random_rays(cp, COUNT, 5)
    # Rays the traversal refuses (non-finite origins, zero or non-finite directions) among
    # them: their keys must stay in range.
    o[:3], d[3:6] = [np.nan, 0, 0], [0, 0, 0]
    o[6], d[7], o[8] = [np.inf, 1, 2], [np.nan, 1, 0], [-1e38, 0, 1e38]
    ray = jit_rays(o, d)
    ray.maxt = mi.Float(np.where(np.arange(COUNT) % 3 == 0, 2.0, np.inf).astype(np.float32))
    B, o3, d3, _, on = X._inputs(ray, True)
    assert ray_order.coherent_order(B.types, o3, d3, on) is not None
    keys = ray_order.cell_keys(B.types, o3, d3, on).numpy()
    assert keys.max() < 1 << (5 * ray_order.ORDER_BITS)
    active = mi.Bool(np.arange(COUNT) % 7 != 0)
    lazy_stats, replay_stats = {}, {}
    lazy = X.intersect(ray, active, lazy_stats, evaluate=False)
    lazy_test = X.test(ray, active, evaluate=False)
    dr.eval(lazy, lazy_stats, lazy_test)
    replayed = X.intersect(ray, active, replay_stats)
    assert replayed[0].numpy().sum() > 1000
    for a, b in zip(lazy, replayed):
        np.testing.assert_array_equal(a.numpy(), b.numpy())
    for name in kernel.STATISTICS:
        np.testing.assert_array_equal(lazy_stats[name].numpy(), replay_stats[name].numpy())
    np.testing.assert_array_equal(lazy_test.numpy(), X.test(ray, active).numpy())


def test04_queries_in_an_evaluated_loop():
    """Inside an evaluated loop (or conditional) Dr.Jit masks scatters by the active lanes,
    and the scatter that answers reordered rays in their own order would leave entries
    unwritten (the process crashed on out-of-range gathers). There the rays keep their order:
    the active lanes get the answers of a query made outside, iteration by iteration, as
    lanes leave the loop."""
    T = types()
    cp = load_bpt(TEAPOT)
    X = ExactIntersector(cp)
    o, d = random_rays(cp, COUNT, 6)
    ray = jit_rays(o, d)
    outside = [v.numpy() for v in X.intersect(ray)]
    outside_test = X.test(ray).numpy()
    assert outside[0].sum() > 1000
    lanes = np.arange(COUNT) % 3
    seen = []

    def body(i, total):
        assert ray_order.scatters_masked(T, COUNT) == (len(seen) > 0)
        assert ray_order.coherent_order(T, T.Array3f(ray.o), T.Array3f(ray.d),
                                        dr.full(T.Bool, True, COUNT)) is None or not seen
        valid, t, uv, index = X.intersect(ray)
        blocked = X.test(ray)
        seen.append((valid.numpy(), t.numpy(), uv.numpy(), index.numpy(), blocked.numpy()))
        return i + 1, total + dr.select(valid, 1, 0)

    start = dr.zeros(mi.UInt32, COUNT)
    dr.while_loop((start, dr.zeros(mi.UInt32, COUNT)),
                  lambda i, total: i <= mi.UInt32(lanes), body, mode="evaluated")
    assert len(seen) == 3
    for iteration, got in enumerate(seen):
        active = lanes >= iteration
        for a, b in zip(got[:4], outside):
            np.testing.assert_array_equal(a[..., active], b[..., active])
        np.testing.assert_array_equal(got[4][active], outside_test[active])
    assert not ray_order.scatters_masked(T, COUNT)
