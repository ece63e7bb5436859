"""Perception: projection vs MuJoCo's camera, contours, 2D ICP known answers, relative motion."""

import cv2
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from scipy.spatial import ConvexHull

from prefail_jax.perception.camera import (body_vertices, pixel_rays, project, scenario_cameras, triangulate,
                                          world_vertices)
from prefail_jax.perception.contour import contour_from_mask, hull_contour, hull_mask, projected_contours
from prefail_jax.perception.icp import icp_batch, rotate, rotation_matrix
from prefail_jax.perception.relative_motion import REFERENCES, compose, relative_at, relative_motion
from prefail_jax.sim import SimConfig, compile_scene, sample_scenarios, world


def random_polygons(rng, batch, radius=(15.0, 40.0)):
    """Irregular convex polygons of 3-6 corners around the origin, padded to 8 vertices."""
    k = rng.integers(3, 7, batch)
    out = np.zeros((batch, 8, 2))
    for i in range(batch):
        a = np.sort(rng.uniform(0, 2 * np.pi, k[i]))
        r = rng.uniform(*radius, k[i])
        out[i] = (np.stack([r * np.cos(a), r * np.sin(a)], 1) + rng.uniform(-5, 5, 2))[np.arange(8) % k[i]]
    return out


def test_projection_matches_mujoco_camera():
    cfg = SimConfig()
    scn = sample_scenarios(jax.random.key(2), cfg, 2)
    info = compile_scene(cfg, "box")
    m = world.world_model(info, jax.tree.map(np.asarray, scn), cfg, 0)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    cams = scenario_cameras(cfg, scn, image_size=96)
    points = np.array([[0.3, -0.2, 0.1], [0.5, 0.1, 0.4], [-0.2, 0.3, 0.0]])
    for k, name in enumerate(("top", "side")):
        cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, name)
        # MuJoCo's camera matrix recipe: pose from mjData, focal length from fovy, principal point
        # at ((W - 1) / 2, (H - 1) / 2) for pixel centres at integers (here: half-integers).
        pos, rot = d.cam_xpos[cid], d.cam_xmat[cid].reshape(3, 3)
        f = 0.5 * 96 / np.tan(np.radians(m.cam_fovy[cid]) / 2)
        intrinsic = np.array([[-f, 0, 47.5], [0, f, 47.5], [0, 0, 1.0]])
        local = (points - pos) @ rot
        img = (intrinsic @ local.T).T
        expected = img[:, :2] / img[:, 2:] + 0.5
        np.testing.assert_allclose(np.asarray(cams.position[0, k]), pos, atol=1e-6)
        px, depth = project(jnp.asarray(points), cams.position[0, k], cams.rotation[k], cams.focal, 96, 96)
        np.testing.assert_allclose(np.asarray(px), expected, atol=1e-3)
        np.testing.assert_allclose(np.asarray(depth), -local[:, 2], atol=1e-6)


def test_both_cameras_triangulate_the_points_they_see():
    cfg = SimConfig()
    cams = scenario_cameras(cfg, sample_scenarios(jax.random.key(3), cfg, 1), image_size=64)
    points = jnp.array([[0.3, -0.2, 0.1], [0.5, 0.1, 0.4], [-0.1, 0.25, 0.2]])
    rays = []
    for k in range(2):
        px, _ = project(points, cams.position[0, k], cams.rotation[k], cams.focal, 64, 64)
        origin, direction = pixel_rays(px, cams.position[0, k], cams.rotation[k], cams.focal, 64, 64)
        # Each ray leaves the camera and passes through its point.
        along = jnp.sum((points - origin) * direction, -1)
        np.testing.assert_allclose(np.asarray(origin + along[:, None] * direction), np.asarray(points), atol=1e-5)
        rays.append((origin, direction))
    np.testing.assert_allclose(np.asarray(triangulate(*rays[0], *rays[1])), np.asarray(points), atol=1e-5)
    # Skew rays: the midpoint of the common perpendicular of x = 0 at z = 0 and y = 0 at z = 1.
    mid = triangulate(jnp.array([0.0, -1, 0]), jnp.array([0.0, 1, 0]), jnp.array([-1.0, 0, 1]), jnp.array([1.0, 0, 0]))
    np.testing.assert_allclose(np.asarray(mid), [0.0, 0.0, 0.5], atol=1e-6)


def test_place_features_known_answers():
    from prefail_jax.perception.place import place_features

    # An object moving 3 mm a frame along x from 0.05 m off-centre on a panel of half size 0.1 x 0.2 m.
    pos = jnp.stack([0.05 + 0.003 * jnp.arange(4.0), jnp.full(4, -0.05), jnp.full(4, 0.02)], -1)[None]
    first = jnp.arange(4)[None] == 0
    out = np.asarray(place_features(pos, first, 30.0, jnp.array([[0.1, 0.2]])))[0]
    np.testing.assert_allclose(out[:, :3], np.asarray(pos[0]), atol=1e-7)
    np.testing.assert_allclose(out[:, 3], [0.0, 0.09, 0.09, 0.09], atol=1e-5)  # m/s; none before frame 0
    np.testing.assert_allclose(out[:, 5], (0.1 - np.asarray(pos[0, :, 0])) / 0.1, atol=1e-6)
    np.testing.assert_allclose(out[:, 6], 0.75, atol=1e-6)


def test_hull_matches_scipy():
    rng = np.random.default_rng(0)
    for _ in range(20):
        p = rng.normal(size=(32, 2)) * 10
        p[5] = p[3]  # a duplicate, as padded vertex sets have
        mask = np.asarray(hull_mask(jnp.asarray(p)))
        assert set(np.flatnonzero(mask)) == set(ConvexHull(p).vertices)


def test_contour_is_evenly_resampled_on_the_hull():
    square = jnp.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0], [5.0, 5.0]])
    c = np.asarray(hull_contour(square, 40))
    steps = np.linalg.norm(np.diff(np.concatenate([c, c[:1]]), axis=0), axis=1)
    np.testing.assert_allclose(steps, 1.0, atol=1e-4)  # perimeter 40, 40 points
    on_edge = np.minimum.reduce([np.abs(c[:, 0]), np.abs(c[:, 0] - 10), np.abs(c[:, 1]), np.abs(c[:, 1] - 10)])
    assert on_edge.max() < 1e-4


def test_mask_contour_matches_the_drawn_polygon():
    poly = np.array([[10.0, 12.0], [52.0, 16.0], [44.0, 54.0], [14.0, 44.0]])
    mask = np.zeros((64, 64), np.uint8)
    cv2.fillPoly(mask, [np.round(poly - 0.5).astype(np.int32)], 1)  # vertices at pixel centres
    c = contour_from_mask(mask, 64)
    ref = np.asarray(hull_contour(jnp.asarray(poly), 256))
    gap = np.sqrt(((c[:, None] - ref[None]) ** 2).sum(-1)).min(1)
    assert c.shape == (64, 2) and gap.mean() < 0.75 and gap.max() < 1.5
    with pytest.raises(ValueError, match="no foreground"):
        contour_from_mask(np.zeros((8, 8)))


@pytest.fixture(scope="module")
def polygon_problems():
    rng = np.random.default_rng(1)
    src = np.asarray(projected_contours(jnp.asarray(random_polygons(rng, 400))))
    angle = rng.uniform(-0.3, 0.3, 400)
    t = rng.uniform(-5, 5, (400, 2))
    dst = np.einsum("bij,bnj->bni", np.asarray(rotation_matrix(jnp.asarray(angle))), src) + t[:, None]
    return rng, src, dst, angle, t


def test_icp_recovers_noise_free_rigid_transforms(polygon_problems):
    rng, src, dst, angle, t = polygon_problems
    res = jax.jit(lambda s, d: icp_batch(s, d, iterations=2000, tol=1e-9))(src, np.roll(dst, 17, axis=1))
    assert np.abs(np.asarray(res.angle) - angle).max() < 1e-4
    assert np.linalg.norm(np.asarray(res.translation) - t, axis=1).max() < 1e-3
    assert np.asarray(res.residual).max() < 1e-3


def _occluded(dst):
    """The targets with a contiguous 10% of each contour missing (58 of 64 points kept)."""
    start = np.random.default_rng(5).integers(0, 64, len(dst))
    keep = np.stack([np.roll(np.arange(64), -s)[:58] for s in start])
    return np.take_along_axis(dst, keep[..., None], 1)


def _noisy_occluded(polygon_problems):
    """0.5 px noise and a contiguous 10% of the target contour missing."""
    rng, src, dst, angle, t = polygon_problems
    noise = np.random.default_rng(6).normal(0, 0.5, (len(src), 58, 2))
    return src, (_occluded(dst) + noise).astype(np.float32), angle, t


def _within(res, angle, t):
    err_a = np.abs(np.asarray(res.angle) - angle)
    err_t = np.linalg.norm(np.asarray(res.translation) - t, axis=1)
    return (err_a < 0.01) & (err_t < 0.5), err_a, err_t


def test_icp_with_noise_and_occlusion(polygon_problems):
    # The bar: within 0.01 rad and 0.5 px in 95% of cases. Point-to-point ICP from the cyclic
    # initialisation (rotations up to 0.3 rad here), trimming the worst 10% of matches: measured 96%
    # (the fit with the true correspondences: 98%).
    src, noisy, angle, t = _noisy_occluded(polygon_problems)
    res = jax.jit(lambda s, d: icp_batch(s, d, closed=False, init_angle=None, trim=0.9))(src, noisy)
    ok, _, _ = _within(res, angle, t)
    assert ok.mean() >= 0.95


def test_closed_contour_icp_with_noise_and_occlusion(polygon_problems):
    # Matching to the nearest point on the target's segments (the default, which does not drift on
    # resampled contours) uses only the normal component of each point's noise: measured about 70%
    # within the bounds on this noisy target, medians well inside them.
    src, noisy, angle, t = _noisy_occluded(polygon_problems)
    res = jax.jit(lambda s, d: icp_batch(s, d, trim=0.9))(src, noisy)
    ok, err_a, err_t = _within(res, angle, t)
    assert np.median(err_a) < 0.006 and np.median(err_t) < 0.25
    assert ok.mean() > 0.65


def test_closed_contour_icp_ignores_an_occluded_stretch(polygon_problems):
    # Noise-free, 10% of the target missing: points facing the gap take no part in the fit. Without
    # that rule 16% of these cases end more than 0.01 rad off; with it about 4%.
    rng, src, dst, angle, t = polygon_problems
    occluded = _occluded(dst).astype(np.float32)
    res = jax.jit(lambda s, d: icp_batch(s, d, iterations=200))(src, occluded)
    _, err_a, _ = _within(res, angle, t)
    assert np.median(err_a) < 1e-4 and np.mean(err_a < 0.01) > 0.92


def test_cyclic_init_finds_large_rotations_of_partial_contours(polygon_problems):
    rng, src, _, _, _ = polygon_problems
    src = src[:100]
    angle = rng.uniform(-np.pi, np.pi, len(src))
    t = rng.uniform(-20, 20, (len(src), 2))
    dst = np.einsum("bij,bnj->bni", np.asarray(rotation_matrix(jnp.asarray(angle))), src) + t[:, None]
    part = np.roll(dst, 23, axis=1)[:, :50].astype(np.float32)  # any start, 50 of 64 points
    # Trimming to 48 of the 64 source points drops the 14 that have no counterpart in the target.
    res = jax.jit(lambda s, d: icp_batch(s, d, init_angle=None, closed=False, trim=0.75))(src, part)
    err = np.abs(np.angle(np.exp(1j * (np.asarray(res.angle) - angle))))
    assert err.max() < 1e-4 and np.abs(np.asarray(res.translation) - t).max() < 1e-3
    with pytest.raises(ValueError, match="at most"):
        icp_batch(part, src, init_angle=None)


def test_default_start_recovers_large_moves_and_keeps_symmetric_contours_still():
    """Issue 13: from the zero start, jagged star polygons moved by up to 0.25 rad and 6 px end in a
    wrong local minimum (reported converged, residual of pixels) in a few % of cases; the default
    "auto" start recovers all of them, and on symmetric contours (an ellipse shifted without rotation)
    keeps the zero rotation where the cyclic correspondence alone may flip it by pi."""
    from benchmarks.bench_icp import star_problems

    src, dst, angle, t = star_problems(400, 96)
    solve = jax.jit(lambda s, d, init: icp_batch(s, d, init_angle=init), static_argnums=2)
    ok = {}
    for init in (0.0, "auto"):
        res = solve(src, dst, init)
        ok[init] = _within(res, angle, t)[0]
    assert ok["auto"].all() and ok[0.0].mean() < 0.99
    wrong = solve(src, dst, 0.0)
    assert np.asarray(wrong.residual)[~ok[0.0]].min() > 1.0  # the wrong minimum shows in the residual
    a = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    ellipse = np.stack([20 * np.cos(a), 12 * np.sin(a)], -1).astype(np.float32) + 32
    shifts = np.random.default_rng(0).normal(0, 3.0, (20, 2)).astype(np.float32)
    res = solve(np.broadcast_to(ellipse, (20, 64, 2)), ellipse + shifts[:, None], "auto")
    assert np.abs(np.asarray(res.angle)).max() < 1e-3
    np.testing.assert_allclose(np.asarray(res.translation), shifts, atol=1e-2)
    with pytest.raises(ValueError, match="init_angle"):
        icp_batch(src, dst, init_angle="cyclic")


@pytest.mark.parametrize("closed", [False, True])
def test_icp_work_queue_matches_one_vmapped_loop(polygon_problems, closed):
    rng, src, dst, _, _ = polygon_problems
    noisy = (dst + np.random.default_rng(7).normal(0, 0.2, dst.shape)).astype(np.float32)
    solve = jax.jit(lambda s, d, slots: icp_batch(s, d, closed=closed, iterations=40, slots=slots),
                    static_argnums=2)
    whole = solve(src, noisy, None)
    for slots in (7, 64):  # 400 problems: a slot count that does not divide the batch, and one that does
        queued = solve(src, noisy, slots)
        # The same iterations in other vector widths: equal up to rounding, which on closed contours
        # (slow linear convergence) can shift where a problem stops by a few iterations.
        np.testing.assert_allclose(np.asarray(queued.angle), np.asarray(whole.angle), atol=1e-4)
        np.testing.assert_allclose(np.asarray(queued.translation), np.asarray(whole.translation), atol=5e-3)
        np.testing.assert_allclose(np.asarray(queued.residual), np.asarray(whole.residual), atol=1e-3)
        # Rounding can move a problem that converges right at the budget across it.
        assert np.mean(np.asarray(queued.converged) == np.asarray(whole.converged)) >= 0.99
        assert np.mean(np.asarray(queued.iterations == whole.iterations)) > (0.85 if closed else 0.99)
    with pytest.raises(ValueError, match="slots"):
        icp_batch(src, dst, slots=0)
    with pytest.raises(ValueError, match="iterations"):
        icp_batch(src, dst, iterations=0)


def test_packed_argmin_is_argmin():
    from prefail_jax.perception.icp import argmin_last

    d2 = np.random.default_rng(8).uniform(0, 100, (50, 64, 128)).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(argmin_last(jnp.asarray(d2))), d2.argmin(-1))
    d2[:, :, 5] = 0.0  # exact zeros and ties: the lowest index wins, as in argmin
    d2[:, :, 9] = 0.0
    assert (np.asarray(argmin_last(jnp.asarray(d2))) == 5).all()


def test_accumulated_motion_of_a_moving_body_matches_ground_truth():
    rng = np.random.default_rng(4)
    base = np.asarray(projected_contours(jnp.asarray(random_polygons(rng, 1)[0] + 32)))
    frames = 60
    angles = 0.4 * np.sin(np.linspace(0, 2, frames))  # rotation and translation from t0
    trans = np.stack([np.linspace(0, 12, frames), 3 * np.sin(np.linspace(0, 3, frames))], 1)
    rot = np.asarray(rotation_matrix(jnp.asarray(angles)))
    contours = np.einsum("tij,nj->tni", rot, base) + trans[:, None]
    steps = icp_batch(contours[:-1], contours[1:], iterations=100)
    acc_angle, acc_t = compose(steps.angle, steps.translation)
    np.testing.assert_allclose(np.asarray(acc_angle), angles, atol=1e-3)
    np.testing.assert_allclose(np.asarray(acc_t), trans, atol=0.05)


@pytest.mark.parametrize("reference", ["origin", "centroid"])
def test_relative_motion_is_zero_when_the_object_moves_with_the_carrier(reference):
    rng = np.random.default_rng(5)
    polys = np.asarray(projected_contours(jnp.asarray(random_polygons(rng, 4) + 32)))  # 2 bodies x 2 cams
    frames = 30
    angles = np.linspace(0, 0.5, frames)
    trans = np.stack([np.linspace(0, 8, frames), np.linspace(0, -5, frames)], 1)
    rot = np.asarray(rotation_matrix(jnp.asarray(angles)))
    move = lambda c: np.einsum("tij,nj->tni", rot, c) + trans[:, None]  # the same rigid motion
    obj = np.stack([move(polys[0]), move(polys[1])])[None]  # (1, 2 cams, T, N, 2)
    car = np.stack([move(polys[2]), move(polys[3])])[None]
    rel = np.asarray(relative_motion(obj, car, iterations=60, reference=reference))
    assert rel.shape == (1, frames, 6)
    assert np.abs(rel).max() < 0.02
    # And when the object slides 4 px along u on top of that, T_oc shows it.
    obj_slid = obj.copy()
    obj_slid[0, :, :, :, 0] += np.linspace(0, 4, frames)[None, :, None]
    rel = np.asarray(relative_motion(obj_slid, car, iterations=60, reference=reference))
    np.testing.assert_allclose(rel[0, -1, [1, 4]], 4.0, atol=0.05)


def test_an_object_turning_in_place_moves_only_at_the_image_origin():
    """An object that turns by 0.3 rad about its own centroid (40 px from the image origin) on a still carrier:
    at the origin reference the ICP translation shows 2 |c| sin(0.15) = 12 px, at the centroid none; both
    show the angle. ``relative_at`` on hand-made body motions gives the same, exactly."""
    rng = np.random.default_rng(6)
    polys = np.asarray(projected_contours(jnp.asarray(random_polygons(rng, 2) * 0.3)))  # small outlines at 0
    centre = np.array([32.0, 24.0])  # |centre| = 40 px
    frames = 12
    angles = np.linspace(0, 0.3, frames)
    rot = np.asarray(rotation_matrix(jnp.asarray(angles)))
    obj = np.einsum("tij,nj->tni", rot, polys[0] - polys[0].mean(0)) + centre  # turns about its centroid
    car = np.broadcast_to(polys[1] * 3 + centre, obj.shape)
    twin = lambda c: np.stack([c, c])[None]  # (1, 2 cams, T, N, 2)
    at = {r: np.asarray(relative_motion(twin(obj), twin(car), iterations=60, reference=r))[0, -1] for r in REFERENCES}
    np.testing.assert_allclose(at["origin"][[0, 3]], 0.3, atol=2e-3)
    np.testing.assert_allclose(at["centroid"][[0, 3]], 0.3, atol=2e-3)
    np.testing.assert_allclose(np.linalg.norm(at["origin"][1:3]), 80 * np.sin(0.15), atol=0.1)
    assert np.linalg.norm(at["centroid"][1:3]) < 0.05
    # The same from body motions: the carrier turned by 0.5 rad and moved; the object on it turned 0.2 rad
    # more about its centroid c0 and slid d in the carrier's frame.
    c0, d, th = np.array([30.0, -10.0]), np.array([1.5, -2.0]), 0.5
    t_c = np.array([4.0, 7.0])
    t_o = np.asarray(rotate(th, c0 + d - np.asarray(rotate(0.2, c0)))) + t_c
    rel = np.asarray(relative_at(np.array([th + 0.2, th]), np.stack([t_o, t_c]), c0, "centroid"))
    np.testing.assert_allclose(rel, np.concatenate([[0.2], np.asarray(rotate(th, d))]), atol=1e-5)
    with pytest.raises(ValueError, match="reference: unknown 'corner'"):
        relative_at(np.zeros(2), np.zeros((2, 2)), c0, "corner")


def test_projected_scene_contours_lie_in_the_image():
    cfg = SimConfig()
    scn = sample_scenarios(jax.random.key(3), cfg, 4)
    obj, car = body_vertices(cfg, scn)
    info = compile_scene(cfg, "box")
    state = world.reset_state(cfg, scn)
    out = world.frame_outputs(cfg, scn, state.qpos[:, None], state.qvel[:, None])
    cams = scenario_cameras(cfg, scn)
    for local, pos, quat in ((obj, out.object_pos, out.object_quat), (car, out.carrier_pos, out.carrier_quat)):
        w = world_vertices(local, pos, quat)
        for k in range(2):
            px, depth = project(w, cams.position[:, k][:, None, None], cams.rotation[k], cams.focal, 64, 64)
            assert np.all(np.asarray(depth) > 0)
            assert np.all((np.asarray(px) > 0) & (np.asarray(px) < 64))
    assert info.nq == 13


@pytest.mark.parametrize("bad, message", [
    (np.zeros((64, 3), np.float32), r"expected \(N, 2\).*got shape \(64, 3\)"),
    (np.zeros((2, 64), np.float32), r"transposed"),
    (np.zeros(64, np.float32), r"got shape \(64,\)"),
    (np.zeros((64, 2), bool), r"real-valued"),
])
def test_icp_names_the_bad_argument(bad, message):
    from prefail_jax.perception.icp import icp, icp_batch

    good = np.random.default_rng(0).normal(size=(64, 2)).astype(np.float32)
    with pytest.raises(ValueError, match="source: .*" + message):
        icp(bad, good)
    with pytest.raises(ValueError, match="target: .*" + message):
        icp(good, bad)
    if bad.ndim >= 1 and bad.dtype != bool:
        with pytest.raises(ValueError, match="source: "):
            icp_batch(bad[None] if bad.ndim == 2 else bad, good[None])
