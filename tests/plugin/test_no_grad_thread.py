"""The training step's work without autograd on a second thread (`no_grad_thread`) against the same
step run on the caller's thread: the consistency target's pass (same loss, same gradients, same random
draws; it really runs beside the online pass, without autograd, with the caller's autocast) and the
weight averages' update after the optimizer step (the same averages as a plain loop of
decay * average + (1 - decay) * online, and nothing reads them or changes the online weights before it
is done)."""

import threading

import pytest
import torch
import tiny_policy

from lerobot_kanweflow import modeling_kanweflow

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
        for p in policy.target_model.parameters() if policy.target_model is not None else ():
            p.add_(0.05 * torch.randn_like(p))
    return policy


def test_threaded_target_pass_gives_the_sequential_step():
    policy = make_policy()
    batch = training_batch(batch=6, seed=3)
    results = {}
    for threaded in (False, True):
        policy.config.no_grad_thread = threaded
        results[threaded] = step(policy, batch, seed=7)
    (loss_seq, logs_seq, grads_seq), (loss_thr, logs_thr, grads_thr) = results[False], results[True]
    torch.testing.assert_close(loss_thr, loss_seq, rtol=1e-6, atol=0)
    assert logs_thr == pytest.approx(logs_seq, rel=1e-6)
    for name, grad in grads_seq.items():
        torch.testing.assert_close(grads_thr[name], grad, rtol=1e-5, atol=1e-7, msg=name)
    # The threaded step drew the same random numbers: the generator is where the sequential one left it.
    torch.manual_seed(7)
    policy.config.no_grad_thread = False
    policy.forward(batch)
    sequential_next = torch.rand(3)
    torch.manual_seed(7)
    policy.config.no_grad_thread = True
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
    policy.config.no_grad_thread = False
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


def train_steps(policy, steps, lr=1e-2):
    optimizer = torch.optim.SGD(policy.get_optim_params(), lr=lr)
    for k in range(steps):
        torch.manual_seed(k)
        loss, _ = policy.forward(training_batch(seed=k))
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
        policy.update()


def record_update_threads(monkeypatch, delay_s=0.0, error=None):
    """Wrap the averages' update: the threads it runs on, each call's end; optionally slow or failing."""
    calls, original = [], modeling_kanweflow.update_ema_

    def wrapped(*args):
        calls.append(threading.current_thread() is threading.main_thread())
        threading.Event().wait(delay_s)
        if error is not None:
            raise error
        original(*args)
        calls.append("done")

    monkeypatch.setattr(modeling_kanweflow, "update_ema_", wrapped)
    return calls


def test_the_averages_update_on_the_no_grad_thread_to_the_sequential_values(monkeypatch):
    results = {}
    for threaded in (False, True):
        policy = make_policy()
        policy.config.no_grad_thread = threaded
        calls = record_update_threads(monkeypatch)
        train_steps(policy, 4)
        # The last step's update may still be queued on the other thread: wait for it before counting.
        policy.settle_averages()
        # Two averages per step: on the main thread, or all on the other one.
        assert [c for c in calls if c != "done"] == [not threaded] * 8
        results[threaded] = policy.state_dict()
    sequential, threaded = results[False], results[True]
    assert sequential.keys() == threaded.keys() and int(threaded["ema_updates"]) == 4
    for name, value in sequential.items():
        torch.testing.assert_close(threaded[name], value, rtol=1e-5, atol=1e-7, msg=name)


def test_the_averages_read_after_update_are_the_updated_ones(monkeypatch, tmp_path):
    """A slow update on the other thread: every way of reading the averages waits for it."""
    from safetensors.torch import load_file

    policy = make_policy()
    train_steps(policy, 3)
    online = {n: p.detach().clone() for n, p in policy.model.named_parameters()}
    before = {n: p.detach().clone() for n, p in policy.ema_model.named_parameters()}
    target_before = {n: p.detach().clone() for n, p in policy.target_model.named_parameters()}
    decay, target_decay = policy.config.ema.decay(3), policy.config.target_ema_decay
    expected = {n: decay * before[n] + (1 - decay) * online[n] for n in online}
    expected_target = {n: target_decay * target_before[n] + (1 - target_decay) * online[n] for n in online}
    readers = {
        "attribute": lambda: dict(policy.ema_model.named_parameters()),
        "state_dict": lambda: {n.removeprefix("ema_model."): v for n, v in policy.state_dict().items()
                               if n.startswith("ema_model.")},
        "saved": lambda: (policy.save_pretrained(tmp_path), {
            n: v for n, v in load_file(tmp_path / "model.safetensors").items()})[1],
    }
    for name, read in readers.items():
        with torch.no_grad():  # back to the averages before the update, then the slow update again
            for n, p in policy.ema_model.named_parameters():
                p.copy_(before[n])
            for n, p in policy.target_model.named_parameters():
                p.copy_(target_before[n])
            policy.ema_updates.fill_(3)
        calls = record_update_threads(monkeypatch, delay_s=0.3)
        policy.update()
        assert "done" not in calls  # still running
        values = read()
        for n, value in expected.items():
            key = n if name != "saved" else "model." + n  # model.safetensors holds the acting weights
            torch.testing.assert_close(values[key], value, rtol=0, atol=1e-6, msg=f"{name}: {n}")
        target = dict(policy.target_model.named_parameters())
        for n, value in expected_target.items():
            torch.testing.assert_close(target[n], value, rtol=0, atol=1e-6, msg=f"{name}: target {n}")
        assert int(policy.ema_updates) == 4


@pytest.mark.parametrize("consistency_target", ["ema", "online"])
def test_forward_returns_only_after_the_pending_update(monkeypatch, consistency_target):
    """The optimizer step after forward writes the online weights the pending update reads."""
    policy = make_policy(consistency_target=consistency_target)
    train_steps(policy, 1)
    calls = record_update_threads(monkeypatch, delay_s=0.3)
    policy.update()
    policy.forward(training_batch())
    assert calls[-1] == "done"


def test_an_error_of_the_background_update_is_raised_by_the_next_forward(monkeypatch):
    policy = make_policy()
    record_update_threads(monkeypatch, error=RuntimeError("update failed"))
    policy.update()
    with pytest.raises(RuntimeError, match="update failed"):
        policy.forward(training_batch())
