"""MJX's Warp implementation (``physics.mjx_impl="warp"``, MuJoCo Warp through MJX) against C MuJoCo, on
the CPU (Warp's CPU kernels): the same batch of box scenarios as ``test_mjx`` rolled out, and a small
batch labelled by the device labeller. MuJoCo Warp compiles its kernels in seconds, not minutes."""

import jax
import numpy as np
import pytest

from conftest import box_config
from prefail_jax.labeling import LabelConfig, Labeler
from prefail_jax.sim import Simulator, sample_scenarios
from prefail_jax.sim.mjx_backend import blank_data


def warp_config(**overrides):
    return box_config(**{"physics.mjx_impl": "warp", **overrides})


def test_warp_rollouts_agree_with_c_mujoco():
    """32 worlds of 2 s in one call: outcomes as C MuJoCo's (MJX-JAX's test asks 0.9 of them), fail frames
    within a few frames, the first half second's object paths within a millimetre (float32 against
    float64). Every world gets its contacts: the shared buffer holds 32 worlds' worth."""
    cfg = warp_config(**{"physics.horizon_s": 2.0})
    scn = sample_scenarios(jax.random.key(21), cfg, 32)
    warp, native = Simulator(cfg, "mjx").rollout(scn), Simulator(cfg, "native").rollout(scn)
    assert np.all(warp.valid) and np.all(native.valid)
    assert np.mean(warp.failed == native.failed) >= 0.9 and (warp.failed & native.failed).sum() >= 5
    both = warp.failed & native.failed
    assert np.median(np.abs(warp.fail_frame - native.fail_frame)[both]) <= 3
    obj = np.abs(np.asarray(warp.qpos)[:, :15, 6:9] - np.asarray(native.qpos)[:, :15, 6:9])
    assert obj.max() < 2e-3, obj.max(axis=(1, 2))
    one, many = (blank_data(cfg, "box", n)._impl.contact__dist.shape[0] for n in (1, 32))
    assert many == 32 * one


def test_warp_device_labels_equal_the_native_labeller_where_the_backends_agree():
    """The device labeller on MuJoCo Warp (its lanes' shared buffers kept without the lanes' axis):
    the same t_fail and t_stop as the native labeller wherever the outcomes agree."""
    cfg = warp_config(**{"physics.horizon_s": 1.0, "estop.settle_s": 0.4})
    scn = sample_scenarios(jax.random.key(21), cfg, 8)
    _, dev = Labeler(Simulator(cfg, "mjx"), LabelConfig(lanes=8)).label_scenarios(scn)
    _, nat = Labeler(Simulator(cfg, "native"), LabelConfig()).label_scenarios(scn)
    agree = dev.failed == nat.failed
    assert agree.mean() >= 0.85 and (dev.failed & nat.failed).sum() >= 1
    same = agree & (dev.t_fail == nat.t_fail)
    np.testing.assert_array_equal(dev.t_stop[same], nat.t_stop[same])


def test_mjx_impl_is_checked(monkeypatch):
    """An unknown implementation is refused when the config is built; Warp without warp-lang when its
    model is built, with the install command."""
    from prefail_jax.sim import mjx_backend
    from prefail_jax.sim.config import ConfigError

    with pytest.raises(ConfigError, match="physics.mjx_impl"):
        box_config(**{"physics.mjx_impl": "cuda"})
    monkeypatch.setattr(mjx_backend, "mjx_warp_installed", lambda: False)
    with pytest.raises(RuntimeError, match=r"warp-lang: pip install -e \"\.\[warp\]\""):
        mjx_backend.put_model(warp_config(**{"physics.horizon_s": 0.7}), "box")


def test_warp_graph_mode_reaches_the_model():
    """``physics.warp_graph`` picks the graph mode MJX hands Warp (``auto``: MJX's own, JAX on a CPU);
    a mode that is not one of warp-lang's is refused with the field's name."""
    import warp

    from prefail_jax.sim import ConfigError
    from prefail_jax.sim.mjx_backend import put_model

    modes = {g: put_model(warp_config(**{"physics.warp_graph": g}), "box").opt._impl.graph_mode for g in ("auto", "none")}
    assert modes == {"auto": warp.JaxCallableGraphMode.JAX, "none": warp.JaxCallableGraphMode.NONE}
    with pytest.raises(ConfigError, match=r"physics\.warp_graph"):
        warp_config(**{"physics.warp_graph": "staged"})
