"""GroupKAN (Eq. 11-14) and the calibration ablations."""

import pytest
import torch

from lerobot_kanweflow.model.group_kan import CALIBRATION_KINDS, DropPath, GroupKAN, build_calibration


def test_groups_are_independent_before_cam():
    torch.manual_seed(0)
    module = GroupKAN(16, groups=4)
    x = torch.randn(2, 5, 16)
    perturbed = x.clone()
    perturbed[..., 4:8] += torch.randn(2, 5, 4)  # group 1 only
    before, after = module.transform(x), module.transform(perturbed)
    for g in (0, 2, 3):
        assert torch.equal(before[..., 4 * g : 4 * g + 4], after[..., 4 * g : 4 * g + 4])
    assert not torch.allclose(before[..., 4:8], after[..., 4:8])


def test_each_group_kan_is_shared_over_time():
    torch.manual_seed(0)
    module = GroupKAN(8, groups=2)
    x = torch.randn(3, 6, 8)
    torch.testing.assert_close(module.transform(x)[:, 2:3], module.transform(x[:, 2:3]))


def test_output_is_eq_14():
    torch.manual_seed(0)
    module = GroupKAN(8, groups=2, affinity_reduction=2)
    x = torch.randn(3, 4, 8)
    pooled = x.mean(dim=1)
    gate = torch.sigmoid(module.cam.expand(torch.nn.functional.silu(module.cam.squeeze(pooled))))  # Eq. 13
    expected = x + module.norm(gate[:, None, :] * module.transform(x))
    torch.testing.assert_close(module(x), expected)


def test_parameter_count_of_default_group_kan():
    module = GroupKAN(64, groups=4)
    kan = 4 * (16 * 16 * 10)  # G KANs of C/G -> C/G, 10 numbers per edge
    cam = 64 * 16 + 16 + 16 * 64 + 64
    assert sum(p.numel() for p in module.parameters()) == kan + cam + 2 * 64


@pytest.mark.parametrize("kind", CALIBRATION_KINDS)
def test_every_kind_builds_and_backpropagates(kind):
    torch.manual_seed(0)
    module = build_calibration(kind, 16)
    x = torch.randn(2, 4, 16, requires_grad=True)
    out = module(x)
    assert out.shape == x.shape
    out.square().sum().backward()
    assert torch.isfinite(x.grad).all()
    if kind == "none":
        assert torch.equal(out, x)
    if kind in ("kan", "mlp"):
        assert module.cam is None


def test_bad_arguments_name_the_field():
    with pytest.raises(ValueError, match="calibration"):
        build_calibration("spline", 16)
    with pytest.raises(ValueError, match="groups"):
        GroupKAN(10, groups=4)
    with pytest.raises(ValueError, match="drop_path"):
        DropPath(1.0)


def test_drop_path_keeps_expectation_and_is_identity_in_eval():
    torch.manual_seed(0)
    drop = DropPath(0.25)
    x = torch.ones(20000, 3)
    out = drop(x)
    kept = out[:, 0] != 0
    assert torch.allclose(out[kept], torch.full_like(out[kept], 1 / 0.75))
    assert abs(kept.float().mean().item() - 0.75) < 0.02
    drop.eval()
    assert torch.equal(drop(x), x)
