"""PointCloudEncoder's training path (recompute only each channel's winning point) against the plain
max-pool over the whole cloud, in float64: same output, same gradients."""

import torch

from lerobot_kanweflow.model.point_encoder import PointCloudEncoder


def plain_forward(encoder: PointCloudEncoder, points: torch.Tensor) -> torch.Tensor:
    """DP3's forward literally: per-point MLP over every point, amax, projection."""
    return encoder.projection(encoder.point_mlp(points).amax(dim=1))


def test_training_path_matches_plain_max_pool_values_and_gradients():
    torch.manual_seed(0)
    encoder = PointCloudEncoder(3).double()
    points = torch.randn(3, 700, 3, dtype=torch.float64, requires_grad=True)  # N = 700 > F = 256
    weight = torch.randn(3, 64, dtype=torch.float64)
    results = []
    for forward in (encoder, lambda p: plain_forward(encoder, p)):
        encoder.zero_grad()
        points.grad = None
        out = forward(points)
        (out * weight).sum().backward()
        grads = {name: p.grad.clone() for name, p in encoder.named_parameters()}
        results.append((out.detach(), points.grad.clone(), grads))
    (out_fast, points_grad_fast, grads_fast), (out_plain, points_grad_plain, grads_plain) = results
    torch.testing.assert_close(out_fast, out_plain, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(points_grad_fast, points_grad_plain, rtol=1e-10, atol=1e-12)
    for name in grads_plain:
        torch.testing.assert_close(grads_fast[name], grads_plain[name], rtol=1e-10, atol=1e-12, msg=name)
    # Only the winning points (at most 256 of 700 per cloud) receive gradient.
    assert ((points_grad_fast.abs().sum(-1) > 0).sum(dim=1) <= 256).all()


def test_small_clouds_and_no_grad_use_the_plain_path():
    torch.manual_seed(1)
    encoder = PointCloudEncoder(6)
    small = torch.randn(2, 50, 6)  # N <= F: plain path with autograd
    torch.testing.assert_close(encoder(small), plain_forward(encoder, small))
    large = torch.randn(2, 400, 6)
    with torch.no_grad():
        torch.testing.assert_close(encoder(large), plain_forward(encoder, large))


def test_no_grad_passes_in_chunks_equal_the_whole_cloud_max(monkeypatch):
    """The no-grad max and the winners, a few clouds at a time, against one pass over every cloud."""
    from lerobot_kanweflow.model import point_encoder

    torch.manual_seed(2)
    encoder = PointCloudEncoder(3, hidden_dims=(8, 16)).double()
    points = torch.randn(7, 300, 3, dtype=torch.float64, requires_grad=True)
    with torch.no_grad():
        whole = encoder.point_mlp(points)  # (7, 300, 16), the plain loop's input
    # Three clouds of 300 points x 16 channels per chunk: pieces of 3, 3 and 1 clouds.
    monkeypatch.setattr(point_encoder, "NO_GRAD_CHUNK_ELEMENTS", 3 * 300 * 16)
    calls = []
    encoder.point_mlp.register_forward_hook(lambda module, args, out: calls.append(args[0].shape[0]))
    with torch.no_grad():
        pooled = encoder.pooled_features(points)
    assert calls == [3, 3, 1]
    torch.testing.assert_close(pooled, whole.amax(dim=1), rtol=0, atol=0)
    calls.clear()
    out = encoder(points)  # with autograd: winners in chunks, then the 16 winners of each cloud again
    assert calls == [3, 3, 1, 7]
    torch.testing.assert_close(out, encoder.projection(whole.amax(dim=1)), rtol=1e-12, atol=1e-12)


def test_a_tie_sends_the_gradient_to_the_first_maximal_point_as_argmax_does():
    """Every point appears twice: each channel's gradient goes to the first copy of its winner only."""
    torch.manual_seed(3)
    encoder = PointCloudEncoder(3, hidden_dims=(8, 16)).double()
    cloud = torch.randn(2, 150, 3, dtype=torch.float64)
    points = torch.cat([cloud, cloud], dim=1).requires_grad_(True)  # (2, 300, 3), N > F = 16
    weight = torch.randn(2, 64, dtype=torch.float64)  # not a plain sum: the final LayerNorm's sum is constant
    (encoder(points) * weight).sum().backward()
    assert points.grad[:, :150].abs().max() > 0 and points.grad[:, 150:].abs().max() == 0
    # The reference: argmax's winners of the plain per-point MLP, the gradient of their features.
    with torch.no_grad():
        winners = encoder.point_mlp(points).argmax(dim=1)  # (2, 16)
    reference = cloud.clone().requires_grad_(True)
    features = encoder.point_mlp(reference)  # (2, 150, 16)
    pooled = features.gather(1, winners.unsqueeze(1)).squeeze(1)
    (encoder.projection(pooled) * weight).sum().backward()
    torch.testing.assert_close(points.grad[:, :150], reference.grad, rtol=1e-10, atol=1e-12)
