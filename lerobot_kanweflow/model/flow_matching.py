"""Multi-segment consistency flow matching with Action Consistency Regularisation (paper Eq. 15-26).

Equation numbers are the paper's ("KAN We Flow?", Section III-C/D/E).
Path (Eq. 15): a_t = (1 - t) a_0 + t a_1, a_0 ~ N(0, I) at t = 0, expert actions a_1 at t = 1.
Segment i of K ends at e_i = (i+1)/K; its decoder jumps to the segment end (Eq. 20):
    f_i(t, a_t) = a_t + (e_i - t) v(a_t, t).
Training, per sample: a time t and its segment i, r = t + dt, and
    endpoint  = ||f_i^theta(t, a_t) - f_i^target(r, a_r)||^2                   (Eq. 21)
    velocity  = ||v^theta(a_t, t) - v^target(a_r, r)||^2                       (Eq. 22)
    L_MFM     = sum_i lambda_i E_t[endpoint + alpha * velocity]                (Eq. 23)
    ACR       = || a_t + (1 - t) v^theta(a_t, t) - a_1 ||^2 on the executed window  (Eq. 24-25)
    loss      = L_MFM + lambda_ACR * ACR                                       (Eq. 26)
The target network is theta^- of Eq. 17-18 (the paper: "the running average of past theta", an EMA
the caller keeps and passes as `target_velocity_fn`, evaluated under no_grad), or, as FlowPolicy
does, the online network itself with gradients through both branches (`target_velocity_fn=None`).

Two rules for drawing t and treating segment ends (`time_sampling`):
- "paper" (default): t ~ mu_i = U[max(i/K, eps), e_i - dt] (Eq. 23's mu_i, with FlowPolicy's smallest
  time eps), so r never leaves the segment and no special case is needed. Segments are assigned
  stratified (sample b gets segment (b + offset) mod K, random offset), so every batch covers all
  segments equally.
- "flowpolicy": FlowPolicy's `compute_loss` (zql-kk/FlowPolicy, `flow_policy_3d/policy/flowpolicy.py`),
  line for line: t = U[0, 1) * (1 - eps) + eps, drawn after the noise like there; t's segment is
  `searchsorted(linspace(0, 1, K + 1), t, side="left").clamp(min=1)`, i.e. (i/K, e_i] (t = 1/2 belongs
  to the first segment); r = min(t + dt, 1) keeps t's segment end even when it crosses it (the target
  then steps back from r to e_i); where r reaches FlowPolicy's `boundary = 1` the target is the exact
  path point a_{e_i}; the velocity term is zeroed where e_i - t <= 1.01 dt (FlowPolicy's margin, so a
  crossing r, and r within 0.01 dt of e_i, are masked). FlowPolicy also runs `nan_to_num` on the
  target velocity; here a non-finite value propagates, so that it is seen rather than hidden.
Segment i's terms are weighted K * lambda_i so the batch mean estimates Eq. 23 (default lambda_i = 1/K:
weight 1, the plain mean over t; FlowPolicy has no lambda_i).

Reduction (`loss_reduction`). Eq. 21-22 are squared norms over the whole chunk (T steps x D action
dims) and Eq. 25 averages the per-step squared norm over the |W| window steps, so literally ACR weighs
1/|W| per squared element and L_MFM 1.
- "mean" (default): every term is a mean over its elements (FlowPolicy's `reduce_op = mean`). This does
  NOT keep the relative weights: per squared element ACR weighs 1/(|W| D) and L_MFM 1/(T D), so ACR
  counts T (= horizon) times more relative to L_MFM than in the literal Eq. 26, and the whole loss is
  T D times smaller.
- "paper": the literal reduction: the per-element means times the elements each norm sums over
  (T D for Eq. 21-22, D for Eq. 25). Without padding this is exactly the batch mean of the paper's
  squared norms; with padding, padded steps count as if they held the mean unpadded value.
Padding: padded steps (`action_is_pad`) are left out of every term; sums are divided by the number
of unpadded elements. Their action values are also replaced by the nearest unpadded action (the
edge value LeRobot's own padding uses) before the path is built, because the velocity network mixes
over time and would otherwise let padded values leak into the unpadded outputs.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

VelocityFn = Callable[[Tensor, Tensor], Tensor]

TIME_SAMPLINGS = ("paper", "flowpolicy")
LOSS_REDUCTIONS = ("mean", "paper")
# FlowPolicy's `masked_losses_v` keeps the velocity term only where segment_end - t > 1.01 * delta.
FLOWPOLICY_VELOCITY_MARGIN = 1.01
# FlowPolicy's `boundary`: where r reaches it, the endpoint target is the exact path point.
FLOWPOLICY_BOUNDARY = 1.0


def hold_nearest_unpadded(actions: Tensor, is_pad: Tensor) -> Tensor:
    """Replace padded steps by the closest earlier unpadded step (or, before the first one, the first).

    actions: (B, T, D), is_pad: (B, T) bool -> (B, T, D). Rows that are all padding are unchanged.
    """
    horizon = actions.shape[1]
    steps = torch.arange(horizon, device=actions.device).expand_as(is_pad)
    last_valid = torch.where(is_pad, torch.full_like(steps, -1), steps).cummax(dim=1).values
    first_valid = (~is_pad).to(torch.int64).argmax(dim=1, keepdim=True).expand_as(steps)
    source = torch.where(last_valid >= 0, last_valid, first_valid)
    return actions.gather(1, source.unsqueeze(-1).expand_as(actions))


@dataclass(frozen=True)
class TrainingPair:
    """One batch's two points of the path, a_t at time t (online network) and a_r at r = t + dt (target).

    target: the expert chunk a_1 with padded steps held at the nearest unpadded one, (B, T, D).
    noise: a_0, (B, T, D). is_pad: (B, T) bool. segment: (B,) int64. t, r: (B,). a_t, a_r: (B, T, D).
    """

    target: Tensor
    noise: Tensor
    is_pad: Tensor
    segment: Tensor
    t: Tensor
    r: Tensor
    a_t: Tensor
    a_r: Tensor


class ConsistencyFlowMatching:
    """The KAN-We-Flow objective and its one-step sampler (see the module docstring).

    Args:
        num_segments: K of Eq. 20-23 (paper and FlowPolicy: 2).
        delta_t: dt between the online and target times (FlowPolicy: 1e-2).
        velocity_weight: alpha of Eq. 19 / 23 (FlowPolicy: 1e-5).
        eps: smallest training time and the inference start time (FlowPolicy: 1e-2).
        segment_weights: lambda_i of Eq. 23, K non-negative numbers; None gives 1/K each.
        acr_weight: lambda_ACR of Eq. 26 (paper: 1; 0 disables ACR, the Table IV ablation).
        time_sampling: "paper" (t ~ mu_i) or "flowpolicy" (FlowPolicy's t and segment-end rule).
        loss_reduction: "mean" (per-element means) or "paper" (the literal squared norms).
    """

    def __init__(
        self,
        num_segments: int = 2,
        delta_t: float = 0.01,
        velocity_weight: float = 1e-5,
        eps: float = 0.01,
        segment_weights: Sequence[float] | None = None,
        acr_weight: float = 1.0,
        time_sampling: str = "paper",
        loss_reduction: str = "mean",
    ):
        if num_segments < 1:
            raise ValueError(f"num_segments: expected >= 1, got {num_segments}")
        if not delta_t > 0.0:
            raise ValueError(f"delta_t: expected > 0, got {delta_t}")
        if not 0.0 <= eps < 1.0:
            raise ValueError(f"eps: expected a value in [0, 1), got {eps}")
        if time_sampling not in TIME_SAMPLINGS:
            raise ValueError(f"time_sampling: expected one of {TIME_SAMPLINGS}, got {time_sampling!r}")
        if loss_reduction not in LOSS_REDUCTIONS:
            raise ValueError(f"loss_reduction: expected one of {LOSS_REDUCTIONS}, got {loss_reduction!r}")
        if time_sampling == "paper" and eps + delta_t >= 1.0 / num_segments:
            raise ValueError(
                f"delta_t: eps + delta_t = {eps + delta_t} leaves no room in the first segment of length {1 / num_segments}"
            )
        if velocity_weight < 0 or acr_weight < 0:
            raise ValueError(
                f"velocity_weight, acr_weight: expected >= 0, got {velocity_weight}, {acr_weight}"
            )
        if segment_weights is None:
            segment_weights = [1.0 / num_segments] * num_segments
        segment_weights = [float(w) for w in segment_weights]
        if len(segment_weights) != num_segments or min(segment_weights) < 0:
            raise ValueError(
                f"segment_weights: expected {num_segments} non-negative numbers, got {segment_weights}"
            )
        self.num_segments = num_segments
        self.delta_t = delta_t
        self.velocity_weight = velocity_weight
        self.eps = eps
        self.segment_weights = segment_weights
        self.acr_weight = acr_weight
        self.time_sampling = time_sampling
        self.loss_reduction = loss_reduction
        # `segment_weights` as a tensor per (device, dtype): built once, not copied to the device (a blocking
        # host-to-device copy) at every training step.
        self._segment_weight_tensors: dict[tuple[torch.device, torch.dtype], Tensor] = {}

    def _segment_weight_tensor(self, like: Tensor) -> Tensor:
        """lambda_i (K,) on `like`'s device, in its dtype."""
        key = (like.device, like.dtype)
        if key not in self._segment_weight_tensors:
            self._segment_weight_tensors[key] = torch.tensor(
                self.segment_weights, dtype=like.dtype, device=like.device
            )
        return self._segment_weight_tensors[key]

    def sample_times(self, batch_size: int, device: torch.device) -> tuple[Tensor, Tensor]:
        """Per-sample segment index (B,) int64 and time t (B,) float32, drawn by the time-sampling rule."""
        if self.time_sampling == "flowpolicy":
            t = torch.rand(batch_size, device=device) * (1 - self.eps) + self.eps
            return self.segment_of(t), t
        offset = torch.randint(self.num_segments, (1,), device=device)
        segment = (torch.arange(batch_size, device=device) + offset) % self.num_segments
        low = (segment.float() / self.num_segments).clamp(min=self.eps)
        high = (segment.float() + 1) / self.num_segments - self.delta_t
        t = low + (high - low) * torch.rand(batch_size, device=device)
        return segment, t

    def segment_of(self, t: Tensor) -> Tensor:
        """The segment index (B,) int64 the rule assigns to times t (B,): [i/K, e_i) for "paper" (where
        mu_i lies), (i/K, e_i] for "flowpolicy" (FlowPolicy's left-sided searchsorted)."""
        if self.time_sampling == "flowpolicy":
            boundaries = torch.linspace(0, 1, self.num_segments + 1, device=t.device, dtype=t.dtype)
            return torch.searchsorted(boundaries, t, side="left").clamp(min=1) - 1
        return (t * self.num_segments).floor().long().clamp(0, self.num_segments - 1)

    def segment_end(self, segment: Tensor, dtype: torch.dtype) -> Tensor:
        """e_i = (i+1)/K (B,) for segment indices (B,); the "flowpolicy" rule reads FlowPolicy's linspace."""
        if self.time_sampling == "flowpolicy":
            return torch.linspace(0, 1, self.num_segments + 1, device=segment.device)[segment + 1].to(dtype)
        return (segment + 1).to(dtype) / self.num_segments

    def training_pair(
        self,
        actions: Tensor,
        action_is_pad: Tensor | None = None,
        noise: Tensor | None = None,
        times: Tensor | None = None,
    ) -> TrainingPair:
        """Draw (unless given) the noise a_0 and times t of a batch and build the two path points the
        online and the target network are evaluated at.

        Args:
            actions: expert chunk a_1, (B, T, D).
            action_is_pad: (B, T) bool, True where the step is padding; None means no padding.
            noise: a_0, (B, T, D); drawn from N(0, I) when None (pass it to know the straight-line velocity).
            times: t, (B,) in [0, 1]; drawn by the time-sampling rule when None (pass them to evaluate the
                loss at chosen times); their segments are then `segment_of(times)`.
        """
        if actions.ndim != 3:
            raise ValueError(f"actions: expected shape (B, T, D), got {tuple(actions.shape)}")
        batch, horizon, _ = actions.shape
        if action_is_pad is None:
            action_is_pad = torch.zeros(batch, horizon, dtype=torch.bool, device=actions.device)
        if action_is_pad.shape != (batch, horizon) or action_is_pad.dtype != torch.bool:
            raise ValueError(
                f"action_is_pad: expected a bool tensor of shape ({batch}, {horizon}), got "
                f"{action_is_pad.dtype} {tuple(action_is_pad.shape)}"
            )
        if noise is None:
            noise = torch.randn_like(actions)
        elif noise.shape != actions.shape:
            raise ValueError(f"noise: expected shape {tuple(actions.shape)}, got {tuple(noise.shape)}")
        if times is None:
            segment, t = self.sample_times(batch, actions.device)
        elif times.shape != (batch,) or not ((times >= 0) & (times <= 1)).all():
            raise ValueError(
                f"times: expected shape ({batch},) with values in [0, 1], got shape {tuple(times.shape)}"
                + (f", values in [{times.min().item()}, {times.max().item()}]" if times.numel() else "")
            )
        else:
            segment, t = self.segment_of(times), times

        target = hold_nearest_unpadded(actions, action_is_pad)
        t = t.to(actions.dtype)
        r = t + self.delta_t
        if self.time_sampling == "flowpolicy":
            r = r.clamp(max=FLOWPOLICY_BOUNDARY)
        t3, r3 = t[:, None, None], r[:, None, None]
        return TrainingPair(
            target=target,
            noise=noise,
            is_pad=action_is_pad,
            segment=segment,
            t=t,
            r=r,
            a_t=(1 - t3) * noise + t3 * target,
            a_r=(1 - r3) * noise + r3 * target,
        )

    def pair_loss(
        self, pair: TrainingPair, v_t: Tensor, v_r: Tensor, acr_window: tuple[int, int] | None = None
    ) -> tuple[Tensor, dict[str, float]]:
        """L_MFM + acr_weight * L_ACR from the online velocity v_t = v^theta(a_t, t) and the target's
        v_r = v^target(a_r, r) at `pair`'s points, both (B, T, D).

        acr_window: [start, stop) steps of the executed actions ([n_obs - 1, n_obs - 1 + n_action_steps));
        None uses the whole chunk.

        Returns:
            The scalar loss and float logs "loss", "cfm_loss", "endpoint_loss", "velocity_loss" (before
            alpha), "acr_loss" (before lambda_ACR), each reduced as `loss_reduction` says.
        """
        target, noise, t, r, segment = pair.target, pair.noise, pair.t, pair.r, pair.segment
        _, horizon, action_dim = target.shape
        start, stop = (0, horizon) if acr_window is None else acr_window
        if not 0 <= start < stop <= horizon:
            raise ValueError(f"acr_window: expected 0 <= start < stop <= {horizon}, got {acr_window}")
        for name, value in (("v_t", v_t), ("v_r", v_r)):
            if value.shape != target.shape:
                raise ValueError(f"{name}: expected shape {tuple(target.shape)}, got {tuple(value.shape)}")
        segment_end = self.segment_end(segment, target.dtype)[:, None, None]
        t3, r3 = t[:, None, None], r[:, None, None]
        f_t = pair.a_t + (segment_end - t3) * v_t
        f_r = pair.a_r + (segment_end - r3) * v_r

        valid = (~pair.is_pad).to(target.dtype)[:, :, None]  # (B, T, 1)
        velocity_valid = valid
        if self.time_sampling == "flowpolicy":
            path_at_end = (1 - segment_end) * noise + segment_end * target
            f_r = torch.where(r3 < FLOWPOLICY_BOUNDARY, f_r, path_at_end)
            far_from_end = (segment_end - t3) > FLOWPOLICY_VELOCITY_MARGIN * self.delta_t  # (B, 1, 1)
            velocity_valid = valid * far_from_end.to(target.dtype)
        sample_weight = (self.num_segments * self._segment_weight_tensor(target))[segment][:, None, None]
        # "paper": the chunk's squared norms (Eq. 21-22) and the per-step ones (Eq. 25) from the means.
        chunk_elements, step_elements = (
            (horizon * action_dim, action_dim) if self.loss_reduction == "paper" else (1, 1)
        )
        element_count = (valid.sum() * action_dim).clamp(min=1)
        endpoint = chunk_elements * (sample_weight * valid * (f_t - f_r).square()).sum() / element_count
        velocity = (
            chunk_elements * (sample_weight * velocity_valid * (v_t - v_r).square()).sum() / element_count
        )
        cfm = endpoint + self.velocity_weight * velocity

        in_window = torch.zeros(horizon, dtype=target.dtype, device=target.device)
        in_window[start:stop] = 1
        window_valid = valid * in_window[None, :, None]
        decoded = pair.a_t + (1 - t3) * v_t  # Eq. 24: one Euler step from t to 1
        acr = (window_valid * (decoded - target).square()).sum() / (window_valid.sum() * action_dim).clamp(
            min=1
        )
        acr = step_elements * acr

        loss = cfm + self.acr_weight * acr
        terms = {
            "loss": loss,
            "cfm_loss": cfm,
            "endpoint_loss": endpoint,
            "velocity_loss": velocity,
            "acr_loss": acr,
        }
        # One device-to-host copy for all the logs (five `.item()` calls would wait on the device five times).
        values = torch.stack([term.detach() for term in terms.values()]).tolist()
        return loss, dict(zip(terms, values, strict=True))

    def loss(
        self,
        velocity_fn: VelocityFn,
        target_velocity_fn: VelocityFn | None,
        actions: Tensor,
        action_is_pad: Tensor | None = None,
        acr_window: tuple[int, int] | None = None,
        noise: Tensor | None = None,
        times: Tensor | None = None,
    ) -> tuple[Tensor, dict[str, float]]:
        """L_MFM + acr_weight * L_ACR for one batch: `training_pair`, both networks, `pair_loss`.

        Args:
            velocity_fn: online network, (a_t (B, T, D), t (B,)) -> (B, T, D).
            target_velocity_fn: target network, same signature, called under no_grad; None makes the
                online network its own target with gradients through both branches (FlowPolicy).
            actions, action_is_pad, noise, times: as `training_pair`.
            acr_window: as `pair_loss`.
        """
        pair = self.training_pair(actions, action_is_pad, noise, times)
        v_t = velocity_fn(pair.a_t, pair.t)
        if target_velocity_fn is None:
            v_r = velocity_fn(pair.a_r, pair.r)
        else:
            with torch.no_grad():
                v_r = target_velocity_fn(pair.a_r, pair.r)
        return self.pair_loss(pair, v_t, v_r, acr_window)

    @torch.no_grad()
    def sample(
        self,
        velocity_fn: VelocityFn,
        noise: Tensor,
        num_steps: int = 1,
        start_time: float | Tensor | None = None,
    ) -> Tensor:
        """Integrate the flow from a_0 = noise to t = 1 with `num_steps` Euler steps.

        The first step is taken at t = eps (the smallest time the network was trained on), and the
        steps cover [eps, 1], so one step is the paper's decode a_1 = a + (1 - eps) v(a, eps) (Eq. 16).
        FlowPolicy steps a full 1.0 from t = eps; the difference is eps * v.
        start_time: start the steps there instead of at eps, with `noise` then a point a_t of the path
        (a partially noised chunk, as Real-Time Chunking starts from); the steps cover [start_time, 1],
        of length (1 - start_time) / num_steps. A float, or a tensor of one start per batch row (B,) or
        for all rows (1,), which is how the exported act path takes it as a graph input (its values are
        then not range-checked: a traced graph cannot branch on them).
        noise: (B, T, D) -> (B, T, D).
        """
        if num_steps < 1:
            raise ValueError(f"num_steps: expected >= 1, got {num_steps}")
        if isinstance(start_time, Tensor):
            start = start_time.to(device=noise.device, dtype=noise.dtype).reshape(-1, 1, 1)
        else:
            start = self.eps if start_time is None else start_time
            if not 0.0 <= start < 1.0:
                raise ValueError(f"start_time: expected a value in [0, 1), got {start_time}")
            start = torch.full((1, 1, 1), start, device=noise.device, dtype=noise.dtype)
        step = (1.0 - start) / num_steps  # (1 | B, 1, 1)
        a = noise
        for index in range(num_steps):
            t = (start + index * step).reshape(-1).expand(noise.shape[0])
            a = a + step * velocity_fn(a, t)
        return a
