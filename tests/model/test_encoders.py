"""Point, image and observation encoders."""

import pytest
import torch

from lerobot_kanweflow.model.image_encoder import ImageEncoder
from lerobot_kanweflow.model.observation_encoder import ObservationEncoder
from lerobot_kanweflow.model.point_encoder import PointCloudEncoder


def test_point_encoder_is_dp3s_and_order_invariant():
    torch.manual_seed(0)
    encoder = PointCloudEncoder(3)
    points = torch.randn(2, 100, 3)
    out = encoder(points)
    assert out.shape == (2, 64)
    torch.testing.assert_close(encoder(points[:, torch.randperm(100)]), out)
    layers = [m for m in encoder.modules() if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in layers] == [(3, 64), (64, 128), (128, 256), (256, 64)]
    assert PointCloudEncoder(6)(torch.randn(1, 10, 6)).shape == (1, 64)
    with pytest.raises(ValueError, match="pointcloud"):
        PointCloudEncoder(4)
    with pytest.raises(ValueError, match="pointcloud"):
        encoder(torch.randn(2, 10, 6))


@pytest.mark.parametrize("size", [(84, 84), (120, 160), (32, 48)])
def test_image_encoder_accepts_any_resolution(size):
    encoder = ImageEncoder(3, out_dim=32)
    assert encoder(torch.rand(2, 3, *size)).shape == (2, 32)


def test_torchvision_backbone_is_opt_in_and_offline():
    pytest.importorskip("torchvision")
    encoder = ImageEncoder(3, out_dim=16, resize=(64, 64), backbone="resnet18")
    assert encoder(torch.rand(1, 3, 64, 64)).shape == (1, 16)


def test_observation_encoder_folds_steps_like_a_loop():
    torch.manual_seed(0)
    encoder = ObservationEncoder(
        state_dim=9, pointcloud_shape=(256, 3), image_shapes={"observation.images.top": (3, 40, 40)}
    )
    assert encoder.feature_dim == 64 + 64 + 64
    obs = {
        "observation.state": torch.randn(3, 2, 9),
        "observation.pointcloud": torch.randn(3, 2, 256, 3),
        "observation.images.top": torch.rand(3, 2, 3, 40, 40),
    }
    out = encoder(obs)
    assert out.shape == (3, 2 * 192)
    per_step = []
    for step in range(2):
        per_step += [
            encoder.pointcloud_encoder(obs["observation.pointcloud"][:, step]),
            encoder.state_encoder(obs["observation.state"][:, step]),
            encoder.image_encoders["0"](obs["observation.images.top"][:, step]),
        ]
    torch.testing.assert_close(out, torch.cat(per_step, dim=-1), rtol=1e-5, atol=1e-5)


def test_state_mlp_is_dp3s():
    encoder = ObservationEncoder(state_dim=9, pointcloud_shape=None)
    layers = [
        (m.in_features, m.out_features) for m in encoder.state_encoder if isinstance(m, torch.nn.Linear)
    ]
    assert layers == [(9, 64), (64, 64)]
    assert encoder({"observation.state": torch.randn(4, 2, 9)}).shape == (4, 128)


def test_observation_encoder_errors_name_the_key():
    encoder = ObservationEncoder(state_dim=9, pointcloud_shape=(128, 3))
    with pytest.raises(KeyError, match="observation.pointcloud"):
        encoder({"observation.state": torch.randn(1, 2, 9)})
    with pytest.raises(ValueError, match="observation.state"):
        encoder(
            {"observation.state": torch.randn(1, 2, 8), "observation.pointcloud": torch.randn(1, 2, 128, 3)}
        )
    with pytest.raises(ValueError, match="state_dim"):
        ObservationEncoder(state_dim=None, pointcloud_shape=None)
