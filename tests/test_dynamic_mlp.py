"""The MLP dynamic models (T-NeRF, D-NeRF) learn the moving ball (``tests/moving_ball.py``) and beat a static NeRF on
its held-out frames, novel views at novel times. In a file of their own so that a parallel run (``make test``)
trains them beside the fast models' tests rather than after them."""

from __future__ import annotations

import pytest
from moving_ball import train_and_score, write_scene

# The MLP models learn slowly: their scene is a ball that fills more of the frame and travels less, between tight
# near and far planes (the cameras are 2.5 from the centre), with low frequencies and 16 coarse samples only: after
# 600 steps nerf 21.2 dB, tnerf 26.2, dnerf 25.2 in 31, 27 and 49 s, where 32 samples gave 21.0, 26.3 and 25.4
# and the suite spent 98, 95 and 161 s on them.
MLP_STEPS = 600
MLP_TRAINING = dict(lr=5e-3, lr_final=5e-4, batch_rays=1024,
                    model_overrides={"position_frequencies": 4, "num_coarse": 16, "num_fine": 0})


@pytest.fixture(scope="module")
def big_ball(tmp_path_factory) -> str:
    return write_scene(tmp_path_factory.mktemp("big_ball"), radius=0.7, travel=0.6, near=1.2, far=3.8)


@pytest.fixture(scope="module")
def static_nerf_psnr(big_ball, tmp_path_factory) -> float:
    return train_and_score(big_ball, tmp_path_factory.mktemp("nerf"), "nerf", "tiny", MLP_STEPS, **MLP_TRAINING)[1]


@pytest.mark.parametrize("model", ["tnerf", "dnerf"])
@pytest.mark.slow
def test_the_mlp_models_learn_the_motion_and_beat_a_static_nerf_on_held_out_times(model, big_ball, static_nerf_psnr,
                                                                                  tmp_path):
    overrides = {**MLP_TRAINING["model_overrides"], **({"time_frequencies": 4} if model == "tnerf" else {
        "deformation": {"width": 64, "depth": 4, "skip": 2, "position_frequencies": 4, "time_frequencies": 4}})}
    before, after = train_and_score(big_ball, tmp_path, model, "tiny", MLP_STEPS,
                                     **{**MLP_TRAINING, "model_overrides": overrides})
    # measured (600 steps): tnerf 7.9 -> 26.2 dB, dnerf 7.7 -> 25.2, the static nerf 7.8 -> 21.2
    assert after > before + 12, (before, after)
    assert after > static_nerf_psnr + 3, (static_nerf_psnr, after)
