import matplotlib.image
import numpy as np

from pam_envs.__main__ import feedforward_episode, main


def test_demo_saves_a_picture_of_both_envs(tmp_path, capsys):
    path = main(["--output", str(tmp_path / "demo.png")])
    image = matplotlib.image.imread(path)
    assert image.ndim == 3 and image.shape[0] > image.shape[1], "two frames stacked vertically"
    out = capsys.readouterr().out
    assert "DCMotor-v0" in out and "PAM-v0" in out


def test_feedforward_tracks_the_pam_closely_at_steady_state():
    # Open-loop inverse of the DC gain: the error is only the transients.
    _, rmse = feedforward_episode("PAM-v0", seed=0)
    assert np.isfinite(rmse) and rmse < 0.005, f"RMSE {rmse} m"
