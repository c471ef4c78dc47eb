import matplotlib.image
import numpy as np
import pytest

from pam_envs.__main__ import feedforward_episode, main


def test_demo_saves_a_picture_of_both_envs(tmp_path, capsys):
    path = main(["--output", str(tmp_path / "demo.png")])
    image = matplotlib.image.imread(path)
    assert image.ndim == 3 and image.shape[0] > image.shape[1], "two frames stacked vertically"
    out = capsys.readouterr().out
    assert "DCMotor-v0" in out and "PAM-v0" in out


def test_feedforward_reaches_a_constant_reference_exactly():
    # Open-loop inverse of the DC gain: once the transient has died out the output is the reference.
    _, rmse, info = feedforward_episode("PAM-v0", seed=0, reference=np.full(1200, 0.045))
    # float32 actions resolve the input to ~3e-7 V, i.e. 2e-9 m of contraction.
    assert info["output"][0] == pytest.approx(0.045, abs=1e-8)
    assert 0 < rmse < 0.01
