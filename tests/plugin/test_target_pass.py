"""The consistency target's pass on a second thread (`target_pass_thread`) against the same step run
one pass after the other: same loss, same gradients, same random draws; and it really runs beside the
online pass, without autograd, with the caller's autocast."""

import threading

import pytest
import torch
import tiny_policy

POINTS = 300  # more points than the cloud encoder's last width, so the winners' path runs


def step(policy, batch, seed):
    """Loss and gradients of one training step from `seed`."""
    policy.zero_grad(set_to_none=True)
    torch.manual_seed(seed)
    loss, logs = policy.forward(batch)
    loss.backward()
    return loss.detach(), logs, {name: p.grad.clone() for name, p in policy.model.named_parameters()}


def training_batch(batch: int = 4, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed + 100)
    cloud = torch.rand(batch, 2, POINTS, 3, generator=g) * 2 - 1
    return tiny_policy.training_batch(batch=batch, seed=seed) | {"observation.pointcloud": cloud}


def make_policy(**overrides):
    policy = tiny_policy.make_policy(points=POINTS, **overrides).train()
    with torch.no_grad():  # a target that differs from the online weights, as after some training
        for p in policy.target_model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return policy


def test_threaded_target_pass_gives_the_sequential_step():
    policy = make_policy()
    batch = training_batch(batch=6, seed=3)
    results = {}
    for threaded in (False, True):
        policy.config.target_pass_thread = threaded
        results[threaded] = step(policy, batch, seed=7)
    (loss_seq, logs_seq, grads_seq), (loss_thr, logs_thr, grads_thr) = results[False], results[True]
    torch.testing.assert_close(loss_thr, loss_seq, rtol=1e-6, atol=0)
    assert logs_thr == pytest.approx(logs_seq, rel=1e-6)
    for name, grad in grads_seq.items():
        torch.testing.assert_close(grads_thr[name], grad, rtol=1e-5, atol=1e-7, msg=name)
    # The threaded step drew the same random numbers: the generator is where the sequential one left it.
    torch.manual_seed(7)
    policy.config.target_pass_thread = False
    policy.forward(batch)
    sequential_next = torch.rand(3)
    torch.manual_seed(7)
    policy.config.target_pass_thread = True
    policy.forward(batch)
    torch.testing.assert_close(torch.rand(3), sequential_next, rtol=0, atol=0)


def test_the_target_runs_on_another_thread_without_grad_under_the_callers_autocast():
    policy = make_policy()
    seen = []

    def record(module, inputs, output):
        seen.append((threading.current_thread() is threading.main_thread(), torch.is_grad_enabled(),
                     torch.is_autocast_enabled("cpu"), output.dtype))

    policy.target_model.velocity_net.register_forward_hook(record)
    batch = training_batch()
    policy.forward(batch)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        policy.forward(batch)
    policy.config.target_pass_thread = False
    policy.forward(batch)
    assert seen[0][:3] == (False, False, False)
    assert seen[1][:3] == (False, False, True)
    assert seen[2][:3] == (True, False, False)


def test_a_failing_online_pass_waits_for_the_target_pass_and_raises():
    policy = make_policy()
    target_done = threading.Event()
    policy.target_model.velocity_net.register_forward_hook(lambda *args: target_done.set())

    def fail(*args):
        raise RuntimeError("online pass failed")

    policy.model.velocity_net.register_forward_hook(fail)
    with pytest.raises(RuntimeError, match="online pass failed"):
        policy.forward(training_batch())
    assert target_done.is_set()


def test_the_two_passes_split_the_intra_op_threads_and_the_callers_count_comes_back():
    policy = make_policy()
    counts = {}
    for name, model in (("online", policy.model), ("target", policy.target_model)):
        def record(*args, name=name):
            counts[name] = torch.get_num_threads()

        model.velocity_net.register_forward_hook(record)
    before = torch.get_num_threads()
    torch.set_num_threads(5)
    try:
        policy.forward(training_batch())
        after = torch.get_num_threads()
    finally:
        torch.set_num_threads(before)
    assert counts == {"online": 3, "target": 2} and after == 5
