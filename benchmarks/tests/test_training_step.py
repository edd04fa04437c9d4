"""benchmarks.speed.training_step at --quick sizes: every setting is timed and, with the point encoder's no-grad
passes forced into several chunks, the 3-step loss trajectory equals the whole-batch one."""

import json

from benchmarks.speed import training_step
from lerobot_kanweflow.model import point_encoder


def test_quick_run_times_every_setting_and_the_chunked_losses_equal_the_whole_batch_ones(
    tmp_path, monkeypatch
):
    calls = []
    original = point_encoder.PointCloudEncoder._reduce_over_points

    def counting(self, points, reduce):
        pieces = []
        hook = self.point_mlp.register_forward_hook(lambda module, args, out: pieces.append(args[0].shape[0]))
        try:
            return original(self, points, reduce)
        finally:
            hook.remove()
            calls.append((point_encoder.NO_GRAD_CHUNK_ELEMENTS, pieces))

    monkeypatch.setattr(point_encoder.PointCloudEncoder, "_reduce_over_points", counting)
    winning_points = point_encoder.winning_points
    # 5 clouds of 64 points x 64 channels per chunk: the batch's 64 clouds (32 x 2 steps) in 13 pieces.
    monkeypatch.setattr(point_encoder, "NO_GRAD_CHUNK_ELEMENTS", 5 * 64 * 64)
    out = tmp_path / "step.json"
    figures = training_step.main(["--quick", "--json", str(out)])
    assert json.loads(out.read_text())["runs"].keys() == figures["runs"].keys() == {"quick_64"}
    run = figures["runs"]["quick_64"]
    assert set(run["times"]) == set(training_step.SETTINGS)
    for row in run["times"].values():
        assert row["samples_per_s"] == 32 / (row["median_ms"] / 1e3)
    before, chunked = run["losses"]["before"], run["losses"]["no_grad_chunks"]
    assert len(before) == 3 and len(set(before)) == 3  # a trajectory, not one repeated value
    assert max(abs(a - b) / abs(b) for a, b in zip(chunked, before, strict=True)) < 1e-6
    # The target pass and the averages on a second thread and one intra-op thread keep the trajectory too.
    for setting in ("target_thread", "averages_thread", "one_thread"):
        losses = run["losses"][setting]
        assert max(abs(a - b) / abs(b) for a, b in zip(losses, before, strict=True)) < 1e-5, setting
    # bfloat16 autocast changes the values (so it did run), within a few percent over 3 steps.
    bf16 = run["losses"]["bf16_autocast"]
    assert 1e-6 < max(abs(a - b) / abs(b) for a, b in zip(bf16, before, strict=True)) < 0.05
    # "before" is one pass over the whole batch, the lever's setting 13 pieces.
    assert {tuple(pieces) for budget, pieces in calls if budget == 2**62} == {(64,)}
    assert {tuple(pieces) for budget, pieces in calls if budget != 2**62} == {(5,) * 12 + (4,)}
    # The lever's setting is restored afterwards.
    assert point_encoder.NO_GRAD_CHUNK_ELEMENTS == 5 * 64 * 64
    assert point_encoder.winning_points is winning_points
