"""Renderer: known-answer masks, purity under vmap, masks vs MuJoCo's renderer.

Run as a script (``python tests/test_render.py IN.npz OUT.npz``) it is the MuJoCo side of the
cross-check: a separate process, so that a missing or crashing GL backend cannot take pytest down.
"""

import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

GL_HELP = ("no working OpenGL backend for mujoco.Renderer: set MUJOCO_GL=egl (needs libEGL, e.g. "
           "apt-get install libegl1) or MUJOCO_GL=osmesa after apt-get install libosmesa6")


def _mujoco_segmentation(request: Path, result: Path) -> None:
    """Renders segmentation masks of the requested frames with C MuJoCo (arm geom group hidden)."""
    import mujoco

    from prefail_jax.sim import SimConfig, compile_scene, world

    req = np.load(request)
    cfg = SimConfig()
    scn = {k[4:]: req[k] for k in req.files if k.startswith("scn_")}
    from prefail_jax.sim.types import Scenario
    scn = Scenario(**scn)
    size = int(req["size"])
    out = []
    for b, qpos in zip(req["world"], req["qpos"]):
        info = compile_scene(cfg, cfg.object.families[int(scn.bucket[b])])
        model = world.world_model(info, scn, cfg, int(b))
        model.vis.quality.offsamples = 0
        data = mujoco.MjData(model)
        data.qpos[:] = qpos
        mujoco.mj_forward(model, data)
        option = mujoco.MjvOption()
        option.geomgroup[1] = 0  # the arm's visual geoms
        with mujoco.Renderer(model, size, size) as renderer:
            renderer.enable_segmentation_rendering()
            per_cam = []
            for cam in ("top", "side"):
                renderer.update_scene(data, camera=cam, scene_option=option)
                seg = renderer.render()
                geom = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)
                per_cam.append(np.where(geom == info.object_geom, 2, np.where(geom == info.carrier_geom, 1, 0)))
        out.append(np.stack(per_cam))
    np.savez(result, masks=np.stack(out).astype(np.int8))


if __name__ == "__main__":
    _mujoco_segmentation(Path(sys.argv[1]), Path(sys.argv[2]))
    sys.exit(0)


from prefail_jax.perception.camera import scenario_cameras  # noqa: E402
from prefail_jax.perception.render import MASK_CARRIER, MASK_OBJECT, render_image, render_rollout, render_scene  # noqa: E402


def _poses(scn_batch, rollout, frames):
    return [jnp.asarray(np.asarray(getattr(rollout, name))[:, frames])
            for name in ("object_pos", "object_quat", "carrier_pos", "carrier_quat")]


def test_carrier_mask_known_area(default_cfg):
    """A level panel straight below the top camera fills the rectangle the pinhole model predicts."""
    from prefail_jax.sim import sample_scenarios

    scn = sample_scenarios(jax.random.key(4), default_cfg, 1)
    scene = render_scene(default_cfg, scn)
    cams = scenario_cameras(default_cfg, scn, image_size=128)
    cam = cams.position[0, 0]
    height = 1.0
    centre = jnp.array([cam[0], cam[1], cam[2] - height - default_cfg.panel.thickness / 2])
    far = jnp.array([5.0, 5.0, 0.5])  # object out of view
    ident = jnp.array([1.0, 0.0, 0.0, 0.0])
    _, mask = render_image(scene.take(0), cam, cams.rotation[0], cams.focal, 128, 128, far, ident,
                           centre, ident)
    hx, hy = np.asarray(scn.panel_half_size[0])
    expected = (2 * hx * cams.focal / height) * (2 * hy * cams.focal / height)
    area = float(np.sum(np.asarray(mask) == MASK_CARRIER))
    assert abs(area - expected) / expected < 0.05
    assert not np.any(np.asarray(mask) == MASK_OBJECT)
    # The object placed on the panel hides part of it from above.
    on_top = centre + jnp.array([0.0, 0.0, 0.1])
    _, mask2 = render_image(scene.take(0), cam, cams.rotation[0], cams.focal, 128, 128, on_top, ident,
                            centre, ident)
    obj = np.asarray(mask2) == MASK_OBJECT
    assert obj.sum() > 4
    assert np.sum(np.asarray(mask2) == MASK_CARRIER) + obj.sum() == pytest.approx(area, abs=2)


def test_render_is_pure_under_vmap(default_cfg, native_batch):
    scn, rollout = native_batch
    sub = scn.take(np.arange(3))
    frames = np.array([0, 40, 80])
    poses = [p[:3] for p in _poses(sub, rollout, frames)]
    cams = scenario_cameras(default_cfg, sub, image_size=32)
    scene = render_scene(default_cfg, sub)
    rgb, mask = jax.jit(render_rollout)(scene, cams, *poses)
    assert rgb.shape == (3, 3, 2, 32, 32, 3) and rgb.dtype == jnp.uint8 and mask.shape == (3, 3, 2, 32, 32)
    b, t, k = 2, 1, 1
    one_rgb, one_mask = render_image(scene.take(b), cams.position[b, k], cams.rotation[k], cams.focal, 32, 32,
                                     poses[0][b, t], poses[1][b, t], poses[2][b, t], poses[3][b, t])
    np.testing.assert_array_equal(np.asarray(one_mask), np.asarray(mask[b, t, k]))
    assert np.abs(np.asarray(one_rgb, int) - np.asarray(rgb[b, t, k], int)).max() <= 1


def _iou(a, b):
    union = np.sum(a | b)
    return np.sum(a & b) / union if union else 1.0


def test_masks_match_mujoco_renderer(default_cfg, native_batch, tmp_path):
    scn, rollout = native_batch
    size = 160
    worlds = np.array([0, 3, 7, 12])
    frames = np.array([0, 45, 90, 130])
    np_scn = jax.tree.map(np.asarray, scn)
    qpos = np.asarray(rollout.qpos)[worlds, frames]
    request = tmp_path / "request.npz"
    np.savez(request, world=worlds, qpos=qpos, size=size,
             **{f"scn_{k}": v for k, v in vars(np_scn).items()})
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    proc = subprocess.run([sys.executable, __file__, str(request), str(tmp_path / "masks.npz")], env=env,
                          capture_output=True, text=True, timeout=600)
    if proc.returncode != 0:
        pytest.skip(f"{GL_HELP} (renderer said: {proc.stderr.strip().splitlines()[-1:]})")
    theirs = np.load(tmp_path / "masks.npz")["masks"]  # (4, 2, H, W)
    sub = scn.take(worlds)
    cams = scenario_cameras(default_cfg, sub, image_size=size)
    poses = [jnp.asarray(np.asarray(getattr(rollout, n))[worlds, frames][:, None])
             for n in ("object_pos", "object_quat", "carrier_pos", "carrier_quat")]
    _, ours = jax.jit(render_rollout)(render_scene(default_cfg, sub), cams, *poses)
    ours = np.asarray(ours)[:, 0]
    checked = 0
    for i in range(len(worlds)):
        for k in range(2):
            for cls in (MASK_CARRIER, MASK_OBJECT):
                a, b = ours[i, k] == cls, theirs[i, k] == cls
                if b.sum() < 30:  # too few pixels for an IoU to mean anything (out of view, hidden)
                    continue
                checked += 1
                assert _iou(a, b) >= 0.9, (i, k, cls, _iou(a, b), a.sum(), b.sum())
    assert checked >= 8
