"""The training step's work without autograd on a second thread (`no_grad_thread`) against the same
step run on the caller's thread: the consistency target's pass (same loss, same gradients, same random
draws; it really runs beside the online pass, without autograd, with the caller's autocast) and the
weight averages' update after the optimizer step (theta^-'s beside the acting EMA's: the same
averages as a plain lerp of each weight, both done when `update()` returns)."""

import copy
import threading

import pytest
import tiny_policy
import torch

from lerobot_kanweflow.policy import weight_averages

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
        seen.append(
            (
                threading.current_thread() is threading.main_thread(),
                torch.is_grad_enabled(),
                torch.is_autocast_enabled("cpu"),
                output.dtype,
            )
        )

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
    calls, original = [], weight_averages.update_ema_

    def wrapped(*args):
        calls.append(threading.current_thread() is threading.main_thread())
        threading.Event().wait(delay_s)
        if error is not None:
            raise error
        original(*args)
        calls.append("done")

    monkeypatch.setattr(weight_averages, "update_ema_", wrapped)
    return calls


def test_the_averages_update_beside_each_other_to_the_sequential_values(monkeypatch):
    results = {}
    for threaded in (False, True):
        policy = make_policy()
        policy.config.no_grad_thread = threaded
        calls = record_update_threads(monkeypatch)
        train_steps(policy, 4)
        # Two averages per step: both on the main thread, or theta^-'s on the other one beside the EMA's.
        on_main = [c for c in calls if c != "done"]
        assert sorted(on_main) == sorted([True] * 4 + [not threaded] * 4)
        results[threaded] = policy.state_dict()
    sequential, threaded = results[False], results[True]
    assert sequential.keys() == threaded.keys() and int(threaded["ema_updates"]) == 4
    for name, value in sequential.items():
        torch.testing.assert_close(threaded[name], value, rtol=1e-5, atol=1e-7, msg=name)


def test_update_returns_with_both_averages_moved(monkeypatch, tmp_path):
    """A slow update of theta^- on the other thread: when `update()` returns, every way of reading the
    averages sees them moved by exactly one step of the plain rule lerp(average, online, 1 - decay)."""
    from safetensors.torch import load_file

    policy = make_policy()
    train_steps(policy, 3)
    online = {n: p.detach().clone() for n, p in policy.model.named_parameters()}
    ema_before = {n: p.detach().clone() for n, p in policy.ema_model.named_parameters()}
    target_before = {n: p.detach().clone() for n, p in policy.target_model.named_parameters()}
    s = 3 - 1  # DP3's warm-up schedule after 3 updates: 1 - (1 + s)^-0.75
    decay, target_decay = 1 - (1 + s) ** -0.75, policy.config.consistency_target_decay
    expected_ema = {n: torch.lerp(ema_before[n], online[n], 1 - decay) for n in online}
    expected_target = {n: torch.lerp(target_before[n], online[n], 1 - target_decay) for n in online}
    calls = record_update_threads(monkeypatch, delay_s=0.3)
    policy.update()
    assert calls.count("done") == 2
    readers = {
        "attribute": lambda: dict(policy.ema_model.named_parameters()),
        "state_dict": lambda: {
            n.removeprefix("ema_model."): v
            for n, v in policy.state_dict().items()
            if n.startswith("ema_model.")
        },
        "parameters": lambda: {
            n.removeprefix("ema_model."): p
            for n, p in policy.named_parameters()
            if n.startswith("ema_model.")
        },
        "saved": lambda: (
            policy.save_pretrained(tmp_path),
            {n.removeprefix("model."): v for n, v in load_file(tmp_path / "model.safetensors").items()},
        )[1],
    }
    for name, read in readers.items():
        values = read()
        for n, value in expected_ema.items():
            torch.testing.assert_close(values[n], value, rtol=0, atol=0, msg=f"{name}: {n}")
    target = dict(policy.target_model.named_parameters())
    for n, value in expected_target.items():
        torch.testing.assert_close(target[n], value, rtol=0, atol=0, msg=f"target {n}")
    assert int(policy.ema_updates) == 4


def test_an_error_of_the_update_on_the_other_thread_is_raised_by_update(monkeypatch):
    policy = make_policy()
    record_update_threads(monkeypatch, error=RuntimeError("update failed"))
    with pytest.raises(RuntimeError, match="update failed"):
        policy.update()


@pytest.mark.parametrize("threaded", [False, True])
def test_training_is_bit_identical_to_a_plain_loop_on_one_thread(threaded):
    """Seeded steps of forward, backward, SGD and `update()` against the same steps written out on one
    thread: the online pass, theta^-'s pass under no_grad, the objective's loss, SGD, and each weight of
    each average moved by lerp(average, online, 1 - decay) with DP3's warm-up schedule by hand. With one
    intra-op thread the no-grad thread's share is one thread too, so every value is the same bit for bit:
    the thread changes when the work happens, never what is computed."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        policy = make_policy()
        policy.config.no_grad_thread = threaded
        online, target, ema = map(copy.deepcopy, (policy.model, policy.target_model, policy.ema_model))
        objective, window = policy.objective, policy.config.executed_window
        target_decay = policy.config.consistency_target_decay
        optimizer = torch.optim.SGD(policy.get_optim_params(), lr=1e-2)
        reference_optimizer = torch.optim.SGD(online.parameters(), lr=1e-2)
        for k in range(4):
            batch = training_batch(seed=k)
            torch.manual_seed(k)
            loss, _ = policy.forward(batch)
            loss.backward()
            optimizer.step()
            optimizer.zero_grad()
            policy.update()

            torch.manual_seed(k)
            observations = {key: batch[key] for key in ("observation.state", "observation.pointcloud")}
            pair = objective.training_pair(batch["action"], batch["action_is_pad"])
            v_t = online.velocity(pair.a_t, pair.t, online.encode(observations))
            with torch.no_grad():
                v_r = target.velocity(pair.a_r, pair.r, target.encode(observations))
            reference_loss, _ = objective.pair_loss(pair, v_t, v_r, window)
            reference_loss.backward()
            reference_optimizer.step()
            reference_optimizer.zero_grad()
            decay = 0.0 if k - 1 <= 0 else 1 - (1 + (k - 1)) ** -0.75
            with torch.no_grad():
                for name, weight in online.named_parameters():
                    target.get_parameter(name).lerp_(weight, 1 - target_decay)
                    ema.get_parameter(name).lerp_(weight, 1 - decay)
                for name, buffer in online.named_buffers():
                    target.get_buffer(name).copy_(buffer)
                    ema.get_buffer(name).copy_(buffer)
            assert torch.equal(loss, reference_loss), k
    finally:
        torch.set_num_threads(threads)
    for mine, reference in ((policy.model, online), (policy.target_model, target), (policy.ema_model, ema)):
        state = reference.state_dict()
        assert not [n for n, v in mine.state_dict().items() if not torch.equal(v, state[n])]
    assert int(policy.ema_updates) == 4
