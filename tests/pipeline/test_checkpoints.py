"""Checkpoints: a pytree survives the round trip; the folder keeps the newest, never a partial."""

import jax.numpy as jnp
import numpy as np
import pytest

from pipeline.checkpoints import DirectorySink, from_bytes, to_bytes


def state():
    return {
        "params": [{"w": jnp.arange(6.0).reshape(2, 3)}],
        "step": jnp.int32(7),
        "m": (jnp.ones(2),),
    }


def test_roundtrip():
    step, restored = from_bytes(state(), to_bytes(state(), 7))
    assert step == 7
    np.testing.assert_array_equal(restored["params"][0]["w"], state()["params"][0]["w"])
    assert restored["step"] == 7


def test_wrong_structure_is_refused():
    other = {"params": [{"w": jnp.zeros((3, 3))}], "step": jnp.int32(0), "m": (jnp.ones(2),)}
    with pytest.raises(ValueError, match="shape"):
        from_bytes(other, to_bytes(state(), 1))


def test_directory_sink_keeps_newest(tmp_path):
    sink = DirectorySink(tmp_path / "ckpt", keep=2)
    assert sink.latest() is None
    for step in (10, 20, 30):
        sink.save(step, to_bytes(state(), step))
    files = sorted(p.name for p in (tmp_path / "ckpt").iterdir())
    assert files == ["step_000000020.npz", "step_000000030.npz"]
    step, data = sink.latest()
    assert step == 30 and from_bytes(state(), data)[0] == 30
