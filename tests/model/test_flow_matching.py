"""ConsistencyFlowMatching (Eq. 15-26) against closed forms, plain loops and FlowPolicy's own loss."""

import pytest
import torch

from lerobot_kanweflow.model.flow_matching import ConsistencyFlowMatching, hold_nearest_unpadded


class Recorder:
    """A velocity function that remembers its inputs."""

    def __init__(self, fn):
        self.fn = fn
        self.calls = []

    def __call__(self, a, t):
        self.calls.append((a.detach().clone(), t.detach().clone(), torch.is_grad_enabled()))
        return self.fn(a, t)


def test_straight_line_velocity_gives_zero_loss():
    torch.manual_seed(0)
    actions = torch.randn(8, 4, 3, dtype=torch.float64)
    noise = torch.randn_like(actions)
    exact = lambda a, t: actions - noise  # noqa: E731
    loss, logs = ConsistencyFlowMatching().loss(exact, exact, actions, acr_window=(1, 4), noise=noise)
    assert logs["endpoint_loss"] < 1e-24 and logs["velocity_loss"] < 1e-24 and logs["acr_loss"] < 1e-24
    assert abs(loss.item()) < 1e-24


def held_actions(actions, is_pad):
    """Padded steps replaced by the closest earlier unpadded step (before the first one: the first), in a loop."""
    held = actions.clone()
    for b in range(actions.shape[0]):
        valid = [u for u in range(actions.shape[1]) if not is_pad[b, u]]
        for u in range(actions.shape[1]):
            if valid:
                earlier = [v for v in valid if v <= u]
                held[b, u] = actions[b, earlier[-1] if earlier else valid[0]]
    return held


def plain_loop_loss(
    online,
    target,
    actions,
    is_pad,
    window,
    noise,
    num_segments,
    delta,
    eps,
    velocity_weight,
    segment_weights,
    acr_weight,
):
    """Eq. 21-26 with the "paper" time rule and "mean" reduction, element by element, from the (a_t, t) and
    (a_r, r) the objective passed to `online` and `target` (Recorders). Checks r = t + delta, t in mu_i, and
    that a_t and a_r lie on one straight path from the noise to the held actions (with `noise` None: the
    path's own noise). Returns (loss, endpoint, velocity, acr) as tensors that differentiate through
    `online.fn`."""
    batch, horizon, dim = actions.shape
    (a_t, t, online_grad), (a_r, r, target_grad) = online.calls[0], target.calls[0]
    assert online_grad and not target_grad
    torch.testing.assert_close(r, t + delta)
    held = held_actions(actions, is_pad)
    if noise is None:  # the path through a_t and a_r, at t and r, meets the actions at 1
        noise = (a_t - t[:, None, None] * held) / (1 - t[:, None, None])
    torch.testing.assert_close(a_t, (1 - t[:, None, None]) * noise + t[:, None, None] * held)
    torch.testing.assert_close(a_r, (1 - r[:, None, None]) * noise + r[:, None, None] * held)
    v_t = online.fn(a_t, t)
    with torch.no_grad():
        v_r = target.fn(a_r, r)
    start, stop = window or (0, horizon)
    endpoint = velocity = acr = 0.0
    count = window_count = 0
    for b in range(batch):
        segment = min(int(t[b].item() * num_segments), num_segments - 1)
        end = (segment + 1) / num_segments
        assert max(segment / num_segments, eps) - 1e-6 <= t[b] <= end - delta + 1e-6
        lam = num_segments * segment_weights[segment]
        for u in range(horizon):
            if is_pad[b, u]:
                continue
            for d in range(dim):
                f_t = a_t[b, u, d] + (end - t[b]) * v_t[b, u, d]
                f_r = a_r[b, u, d] + (end - r[b]) * v_r[b, u, d]
                endpoint = endpoint + lam * (f_t - f_r) ** 2
                velocity = velocity + lam * (v_t[b, u, d] - v_r[b, u, d]) ** 2
                count += 1
                if start <= u < stop:
                    decoded = a_t[b, u, d] + (1 - t[b]) * v_t[b, u, d]
                    acr = acr + (decoded - actions[b, u, d]) ** 2
                    window_count += 1
    endpoint, velocity, acr = endpoint / count, velocity / count, acr / window_count
    return endpoint + velocity_weight * velocity + acr_weight * acr, endpoint, velocity, acr


# (dtype, ConsistencyFlowMatching kwargs, seed, padding, noise given, ACR window)
PLAIN_LOOP_CASES = [
    (torch.float64, {"segment_weights": [0.2, 0.8], "velocity_weight": 0.3}, 1, True, True, (1, 3)),
    (torch.float32, {}, 0, False, True, (1, 4)),
    (
        torch.float64,
        {
            "num_segments": 3,
            "segment_weights": [0.2, 0.3, 0.5],
            "delta_t": 0.02,
            "eps": 0.05,
            "velocity_weight": 0.3,
            "acr_weight": 0.5,
        },
        1,
        True,
        False,
        (0, 3),
    ),
    (torch.float32, {"num_segments": 2, "velocity_weight": 1.0}, 2, True, True, None),
]


@pytest.mark.parametrize(
    "dtype, kwargs, seed, pad, give_noise, window",
    PLAIN_LOOP_CASES,
    ids=[
        "float64-weighted-padded",
        "float32-defaults",
        "float64-K3-noise-drawn",
        "float32-padded-whole-chunk",
    ],
)
def test_loss_logs_and_gradients_match_a_plain_loop(dtype, kwargs, seed, pad, give_noise, window):
    generator = torch.Generator().manual_seed(seed)
    batch, horizon, dim = 8, 4, 3
    actions = torch.randn(batch, horizon, dim, generator=generator, dtype=dtype)
    noise = torch.randn(batch, horizon, dim, generator=generator, dtype=dtype) if give_noise else None
    weight = torch.randn(dim, dim, generator=generator, dtype=dtype).requires_grad_(True)
    bias = torch.randn(horizon, 1, generator=generator, dtype=dtype).requires_grad_(True)
    mixing = torch.randn(dim, dim, generator=generator, dtype=dtype)
    is_pad = torch.zeros(batch, horizon, dtype=torch.bool)
    if pad:
        is_pad[0, 3] = is_pad[2, 2:] = is_pad[5, :1] = True
    online = Recorder(lambda a, t: torch.tanh(a @ weight) + bias * torch.sin(3 * t)[:, None, None])
    target = Recorder(lambda a, t: 0.5 * a.cumsum(dim=1) @ mixing - t[:, None, None] ** 2)
    objective = ConsistencyFlowMatching(**kwargs)
    loss, logs = objective.loss(online, target, actions, is_pad if pad else None, window, noise=noise)
    grads = torch.autograd.grad(loss, (weight, bias))

    expected, endpoint, velocity, acr = plain_loop_loss(
        online,
        target,
        actions,
        is_pad,
        window,
        noise,
        objective.num_segments,
        objective.delta_t,
        objective.eps,
        objective.velocity_weight,
        objective.segment_weights,
        objective.acr_weight,
    )
    rel = 1e-10 if dtype == torch.float64 else 1e-5
    assert logs["endpoint_loss"] == pytest.approx(endpoint.item(), rel=rel)
    assert logs["velocity_loss"] == pytest.approx(velocity.item(), rel=rel)
    assert logs["acr_loss"] == pytest.approx(acr.item(), rel=rel)
    assert logs["cfm_loss"] == pytest.approx(
        (endpoint + objective.velocity_weight * velocity).item(), rel=rel
    )
    assert loss.item() == pytest.approx(expected.item(), rel=rel)
    for got, want in zip(grads, torch.autograd.grad(expected, (weight, bias)), strict=True):
        torch.testing.assert_close(got, want, rtol=rel, atol=rel * want.abs().max().item())


def test_padded_actions_change_nothing():
    torch.manual_seed(2)
    actions = torch.randn(4, 8, 3)
    is_pad = torch.zeros(4, 8, dtype=torch.bool)
    is_pad[:, 6:] = True
    is_pad[2, :1] = True
    noise = torch.randn_like(actions)
    mixing = torch.randn(8, 8)
    net = lambda a, t: torch.einsum("ts,bsd->btd", mixing, a) * (1 + t[:, None, None])  # noqa: E731
    perturbed = actions.clone()
    perturbed[is_pad] = 1e3 * torch.randn(int(is_pad.sum()), 3)
    results = []
    for batch_actions in (actions, perturbed):
        torch.manual_seed(3)
        results.append(
            ConsistencyFlowMatching().loss(net, net, batch_actions, is_pad, (1, 4), noise=noise)[1]
        )
    assert results[0] == results[1]


def test_hold_nearest_unpadded():
    actions = torch.arange(5.0).reshape(1, 5, 1)
    is_pad = torch.tensor([[True, False, False, True, True]])
    assert hold_nearest_unpadded(actions, is_pad).flatten().tolist() == [1.0, 1.0, 2.0, 2.0, 2.0]


def test_time_sampling_covers_segments_within_mu_i():
    torch.manual_seed(0)
    objective = ConsistencyFlowMatching(num_segments=2, delta_t=0.01, eps=0.01)
    segment, t = objective.sample_times(1000, torch.device("cpu"))
    assert (segment == 0).sum() == 500 and (segment == 1).sum() == 500
    low = torch.where(segment == 0, 0.01, 0.5)
    high = torch.where(segment == 0, 0.49, 0.99)
    assert ((t >= low) & (t <= high)).all()


def test_gradient_flows_only_through_the_online_network():
    torch.manual_seed(0)
    online_weight = torch.ones(1, requires_grad=True)
    target_weight = torch.ones(1, requires_grad=True)
    actions = torch.randn(4, 4, 2)
    loss, _ = ConsistencyFlowMatching().loss(
        lambda a, t: online_weight * a, lambda a, t: target_weight * a, actions
    )
    loss.backward()
    assert online_weight.grad is not None and target_weight.grad is None


def test_one_step_sample_is_the_euler_decode():
    noise = torch.randn(3, 4, 2)
    calls = []

    def field(a, t):
        calls.append(t.clone())
        return 2 * a + 1

    objective = ConsistencyFlowMatching(eps=0.01)
    out = objective.sample(field, noise)
    torch.testing.assert_close(out, noise + 0.99 * (2 * noise + 1))
    torch.testing.assert_close(calls[0], torch.full((3,), 0.01))
    # A constant field integrates exactly with any number of steps.
    constant = objective.sample(lambda a, t: torch.ones_like(a), noise, num_steps=5)
    torch.testing.assert_close(constant, noise + 0.99)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"num_segments": 0}, "num_segments"),
        ({"segment_weights": [1.0]}, "segment_weights"),
        ({"delta_t": 0.6}, "delta_t"),
        ({"eps": 1.0}, "eps"),
    ],
)
def test_bad_configuration_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        ConsistencyFlowMatching(**kwargs)


def test_bad_batch_names_the_field():
    objective = ConsistencyFlowMatching()
    net = lambda a, t: a  # noqa: E731
    actions = torch.zeros(2, 4, 3)
    with pytest.raises(ValueError, match="action_is_pad"):
        objective.loss(net, net, actions, torch.zeros(2, 4))
    with pytest.raises(ValueError, match="acr_window"):
        objective.loss(net, net, actions, acr_window=(3, 6))
    with pytest.raises(ValueError, match="noise"):
        objective.loss(net, net, actions, noise=torch.zeros(2, 4, 2))


# --- The "flowpolicy" rule against FlowPolicy's own loss.
def flowpolicy_compute_loss(model, target, a0, t, num_segments=2, boundary=1, delta=1e-2, alpha=1e-5):
    """zql-kk/FlowPolicy `FlowPolicy.compute_loss` (flow_policy_3d/policy/flowpolicy.py), line by line,
    from the point where a0 and t are drawn. With `obs_as_global_cond=True` (FlowPolicy's setting) the
    inpainting mask is all False, so its two masking lines change nothing and are left out, as are the
    `threshold == 0` early returns (boundary is 1). `model(x, t)` stands for `self.model(x, t*99, ...)`.
    Returns the loss and the batch means of losses_f and losses_v.
    """
    reduce_op = torch.mean
    r = torch.clamp(t + delta, max=1.0)
    t_expand = t.view(-1, 1, 1).repeat(1, target.shape[1], target.shape[2])
    r_expand = r.view(-1, 1, 1).repeat(1, target.shape[1], target.shape[2])
    xt = t_expand * target + (1.0 - t_expand) * a0
    xr = r_expand * target + (1.0 - r_expand) * a0

    segments = torch.linspace(0, 1, num_segments + 1, dtype=t.dtype)
    seg_indices = torch.searchsorted(segments, t, side="left").clamp(min=1)
    segment_ends = segments[seg_indices]
    segment_ends_expand = segment_ends.view(-1, 1, 1).repeat(1, target.shape[1], target.shape[2])
    x_at_segment_ends = segment_ends_expand * target + (1.0 - segment_ends_expand) * a0

    def f_euler(t_expand, segment_ends_expand, xt, vt):
        return xt + (segment_ends_expand - t_expand) * vt

    def threshold_based_f_euler(t_expand, segment_ends_expand, xt, vt, threshold, x_at_segment_ends):
        less_than_threshold = t_expand < threshold
        return (
            less_than_threshold * f_euler(t_expand, segment_ends_expand, xt, vt)
            + (~less_than_threshold) * x_at_segment_ends
        )

    vt = model(xt, t)
    vr = model(xr, r)
    vr = torch.nan_to_num(vr)
    ft = f_euler(t_expand, segment_ends_expand, xt, vt)
    fr = threshold_based_f_euler(r_expand, segment_ends_expand, xr, vr, boundary, x_at_segment_ends)

    losses_f = torch.square(ft - fr)
    losses_f = reduce_op(losses_f.reshape(losses_f.shape[0], -1), dim=-1)

    def masked_losses_v(vt, vr, threshold, segment_ends, t):
        less_than_threshold = t_expand < threshold
        far_from_segment_ends = (segment_ends - t) > 1.01 * delta
        far_from_segment_ends = far_from_segment_ends.view(-1, 1, 1).repeat(
            1, target.shape[1], target.shape[2]
        )
        losses_v = torch.square(vt - vr)
        losses_v = less_than_threshold * far_from_segment_ends * losses_v
        return reduce_op(losses_v.reshape(losses_v.shape[0], -1), dim=-1)

    losses_v = masked_losses_v(vt, vr, boundary, segment_ends, t)
    loss = torch.mean(losses_f + alpha * losses_v)
    return loss, losses_f.mean(), losses_v.mean()


# Times at every kind of place: eps, inside a segment, r within FlowPolicy's 1.01 dt margin of the
# boundary without crossing it, r crossing 1/2, t = 1/2 itself (first segment), just after it, r
# clamped to 1, and t = 1.
CROSSING_TIMES = [0.01, 0.2, 0.48995, 0.4905, 0.495, 0.5, 0.5001, 0.75, 0.985, 0.9905, 0.999, 1.0]


def _parametric_field(dim, horizon, dtype, seed=0):
    generator = torch.Generator().manual_seed(seed)
    weight = torch.randn(dim, dim, generator=generator, dtype=dtype).requires_grad_(True)
    bias = torch.randn(horizon, 1, generator=generator, dtype=dtype).requires_grad_(True)
    return (
        (lambda a, t: torch.tanh(a @ weight) + bias * torch.sin(3 * t)[:, None, None] + t[:, None, None]),
        weight,
        bias,
    )


def test_flowpolicy_rule_reproduces_flowpolicys_loss_and_gradients():
    torch.manual_seed(0)
    times = torch.tensor(CROSSING_TIMES, dtype=torch.float64)
    actions = torch.randn(len(times), 4, 3, dtype=torch.float64)
    noise = torch.randn_like(actions)
    velocity = 0.3
    ours_field, ours_weight, ours_bias = _parametric_field(3, 4, torch.float64)
    theirs_field, theirs_weight, theirs_bias = _parametric_field(3, 4, torch.float64)
    objective = ConsistencyFlowMatching(velocity_weight=velocity, acr_weight=0.0, time_sampling="flowpolicy")
    loss, logs = objective.loss(ours_field, None, actions, noise=noise, times=times)
    expected, endpoint, velocity_term = flowpolicy_compute_loss(
        theirs_field, actions, noise, times, alpha=velocity
    )
    assert logs["endpoint_loss"] == pytest.approx(endpoint.item(), rel=1e-12)
    assert logs["velocity_loss"] == pytest.approx(velocity_term.item(), rel=1e-12)
    assert loss.item() == pytest.approx(expected.item(), rel=1e-12)
    # The online network is its own target, differentiated through both branches as in FlowPolicy.
    loss.backward()
    expected.backward()
    torch.testing.assert_close(ours_weight.grad, theirs_weight.grad, rtol=1e-10, atol=1e-14)
    torch.testing.assert_close(ours_bias.grad, theirs_bias.grad, rtol=1e-10, atol=1e-14)


def test_flowpolicy_rule_draws_noise_and_t_as_flowpolicy_does():
    actions = torch.randn(64, 4, 3)
    field, _, _ = _parametric_field(3, 4, torch.float32)
    objective = ConsistencyFlowMatching(acr_weight=0.0, time_sampling="flowpolicy")
    torch.manual_seed(7)
    loss, _ = objective.loss(field, None, actions)
    torch.manual_seed(7)
    a0 = torch.randn(actions.shape)  # FlowPolicy: a0 = torch.randn(trajectory.shape), then t
    t = torch.rand(actions.shape[0]) * (1 - 0.01) + 0.01
    expected, _, _ = flowpolicy_compute_loss(field, actions, a0, t)
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)


def test_flowpolicy_boundary_targets_are_the_path_points():
    """Where r = t + dt reaches 1 the target is the data a_1; where r crosses 1/2 the target decodes
    back to t's own segment end: f_r = a_r + (1/2 - r) w(a_r, r)."""
    torch.manual_seed(1)
    actions = torch.randn(2, 4, 3, dtype=torch.float64)
    noise = torch.randn_like(actions)
    online = lambda a, t: 2 * a + 1  # noqa: E731
    target = Recorder(lambda a, t: 50 * torch.cos(a) + 10 * t[:, None, None])
    objective = ConsistencyFlowMatching(time_sampling="flowpolicy")
    _, logs = objective.loss(
        online, target, actions, noise=noise, times=torch.tensor([0.995, 0.497], dtype=torch.float64)
    )
    # FlowPolicy clamps r to 1: the target network is never asked about times past the data.
    assert target.calls[0][1].tolist() == pytest.approx([1.0, 0.507], abs=1e-15)

    def path(s, b):
        return (1 - s) * noise[b] + s * actions[b]

    f_t0 = path(0.995, 0) + (1.0 - 0.995) * (2 * path(0.995, 0) + 1)
    f_r0 = actions[0]
    f_t1 = path(0.497, 1) + (0.5 - 0.497) * (2 * path(0.497, 1) + 1)
    r1 = 0.497 + 0.01
    f_r1 = path(r1, 1) + (0.5 - r1) * (50 * torch.cos(path(r1, 1)) + 10 * r1)
    expected = ((f_t0 - f_r0).square().sum() + (f_t1 - f_r1).square().sum()) / actions.numel()
    assert logs["endpoint_loss"] == pytest.approx(expected.item(), rel=1e-12)


def test_flowpolicy_velocity_mask_is_where_r_reaches_the_segment_end():
    torch.manual_seed(2)
    actions = torch.randn(1, 4, 3, dtype=torch.float64)
    noise = torch.randn_like(actions)
    online = lambda a, t: a  # noqa: E731
    target = lambda a, t: a + 1  # noqa: E731  (v_t - v_r is never 0)
    objective = ConsistencyFlowMatching(time_sampling="flowpolicy")
    for t in CROSSING_TIMES:
        _, logs = objective.loss(
            online, target, actions, noise=noise, times=torch.tensor([t], dtype=torch.float64)
        )
        end = 0.5 if t <= 0.5 else 1.0
        masked = end - t <= 1.01 * 0.01
        assert (logs["velocity_loss"] == 0.0) == masked, t


def test_flowpolicy_times_lie_in_eps_1_with_flowpolicys_segments():
    torch.manual_seed(3)
    objective = ConsistencyFlowMatching(num_segments=2, eps=0.01, time_sampling="flowpolicy")
    segment, t = objective.sample_times(200_000, torch.device("cpu"))
    assert t.min() >= 0.01 and t.max() <= 1.0
    assert torch.equal(segment, (t > 0.5).long())  # (0, 1/2] and (1/2, 1]
    # Uniform on [eps, 1): the band (1/2 - dt, 1/2] that mu_i never draws holds dt / (1 - eps) of them.
    assert ((t > 0.49) & (t <= 0.5)).float().mean().item() == pytest.approx(0.01 / 0.99, abs=1.5e-3)
    assert t.mean().item() == pytest.approx(0.505, abs=3e-3)
    paper_segment, paper_t = ConsistencyFlowMatching().sample_times(200_000, torch.device("cpu"))
    assert not ((paper_t > 0.49) & (paper_t <= 0.5)).any() and paper_t.max() <= 0.99
    assert torch.equal(ConsistencyFlowMatching().segment_of(paper_t), paper_segment)


def test_the_online_target_is_differentiated_and_the_ema_target_is_not():
    """d loss / d w by hand for v = w a t (at w = 1): the EMA target contributes no gradient, the online
    target (`target_velocity_fn=None`) adds its branch's."""
    torch.manual_seed(5)
    actions = torch.randn(4, 4, 2, dtype=torch.float64)
    noise = torch.randn_like(actions)
    times = torch.tensor([0.1, 0.3, 0.6, 0.8], dtype=torch.float64)
    t3, r3 = times[:, None, None], (times + 0.01)[:, None, None]
    end = torch.where(t3 < 0.5, 0.5, 1.0)
    a_t, a_r = (1 - t3) * noise + t3 * actions, (1 - r3) * noise + r3 * actions
    endpoint_diff = (a_t + (end - t3) * a_t * t3) - (a_r + (end - r3) * a_r * r3)
    velocity_diff = a_t * t3 - a_r * r3
    n, alpha = actions.numel(), 1e-5
    d_online = (2 * endpoint_diff * (end - t3) * a_t * t3).sum() / n + alpha * (
        2 * velocity_diff * a_t * t3
    ).sum() / n
    d_target = (
        -(2 * endpoint_diff * (end - r3) * a_r * r3).sum() / n
        - alpha * (2 * velocity_diff * a_r * r3).sum() / n
    )
    for sampling in ("paper", "flowpolicy"):
        weight = torch.ones(1, dtype=torch.float64, requires_grad=True)
        field = lambda a, t, weight=weight: weight * a * t[:, None, None]  # noqa: E731
        objective = ConsistencyFlowMatching(acr_weight=0.0, time_sampling=sampling)
        online_loss, _ = objective.loss(field, None, actions, noise=noise, times=times)
        (online_grad,) = torch.autograd.grad(online_loss, weight)
        ema_loss, _ = objective.loss(field, field, actions, noise=noise, times=times)
        (ema_grad,) = torch.autograd.grad(ema_loss, weight)
        assert online_loss.item() == pytest.approx(ema_loss.item(), rel=1e-12)
        assert ema_grad.item() == pytest.approx(d_online.item(), rel=1e-10)
        assert online_grad.item() == pytest.approx((d_online + d_target).item(), rel=1e-10)


def test_paper_reduction_is_the_literal_squared_norms():
    """Eq. 21-23 sum over the chunk, Eq. 25 averages the per-step norm over the window (no padding)."""
    torch.manual_seed(4)
    batch, horizon, dim = 6, 4, 3
    actions = torch.randn(batch, horizon, dim, dtype=torch.float64)
    noise = torch.randn_like(actions)
    weight = torch.randn(dim, dim, dtype=torch.float64)
    online = Recorder(lambda a, t: a @ weight + t[:, None, None])
    target = Recorder(lambda a, t: 0.5 * a - t[:, None, None])
    objective = ConsistencyFlowMatching(velocity_weight=0.3, loss_reduction="paper")
    loss, logs = objective.loss(online, target, actions, acr_window=(1, 4), noise=noise)
    a_t, t, _ = online.calls[0]
    a_r, r, _ = target.calls[0]
    v_t, v_r = online.fn(a_t, t), target.fn(a_r, r)
    endpoint = velocity = acr = 0.0
    for b in range(batch):
        end = 0.5 if t[b] < 0.5 else 1.0
        endpoint += (
            (a_t[b] + (end - t[b]) * v_t[b]) - (a_r[b] + (end - r[b]) * v_r[b])
        ).square().sum() / batch
        velocity += (v_t[b] - v_r[b]).square().sum() / batch
        decoded = a_t[b] + (1 - t[b]) * v_t[b]
        acr += sum((decoded[u] - actions[b, u]).square().sum() for u in (1, 2, 3)) / 3 / batch
    assert logs["endpoint_loss"] == pytest.approx(endpoint.item(), rel=1e-10)
    assert logs["velocity_loss"] == pytest.approx(velocity.item(), rel=1e-10)
    assert logs["acr_loss"] == pytest.approx(acr.item(), rel=1e-10)
    assert loss.item() == pytest.approx((endpoint + 0.3 * velocity + acr).item(), rel=1e-10)


@pytest.mark.parametrize(
    "kwargs, field",
    [({"time_sampling": "uniform"}, "time_sampling"), ({"loss_reduction": "sum"}, "loss_reduction")],
)
def test_bad_rule_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        ConsistencyFlowMatching(**kwargs)


def test_bad_times_name_the_field():
    net = lambda a, t: a  # noqa: E731
    with pytest.raises(ValueError, match="times"):
        ConsistencyFlowMatching().loss(net, net, torch.zeros(2, 4, 3), times=torch.tensor([0.5, 1.5]))
