"""Bidirectional WKV aggregation of RWKV time mixing (paper Eq. 2-3), in parallel form.

RWKV-4 computes, for every channel c and query time t (paper Eq. 2, 1-based indices)

    fwd_t = [sum_{i<t} exp(-(t-1-i) w + k_i) v_i + exp(u + k_t) v_t]
            / [sum_{i<t} exp(-(t-1-i) w + k_i)     + exp(u + k_t)]

with a recurrence over t. The same scan is applied to the time-reversed sequence and the two
separately normalised results are summed (Eq. 3): ``wkv_t = fwd_t + bwd_t``.

For the short action horizons of a policy (T <= 16) the recurrence is replaced by its closed form:
each scan is a softmax over the keys i of the logits

    -(|t - i| - 1) w + k_i   (i != t),        u + k_t   (i == t),

masked to i <= t (forward) or i >= t (backward). Because ``t-1-i = |t-i|-1`` for i < t and
``i-1-t = |t-i|-1`` for i > t, the forward and backward scans share one logits tensor. The softmax
subtracts the row maximum, so large |k| never overflows (the RWKV-4 CUDA kernel keeps a running
maximum for the same reason). Cost is O(B T^2 C) memory, trivial for T <= 16.
"""

from __future__ import annotations

import torch
from torch import Tensor


def _check_inputs(k: Tensor, v: Tensor, decay: Tensor, bonus: Tensor) -> None:
    if k.dim() != 3:
        raise ValueError(f"k must have shape (B, T, C), got {tuple(k.shape)}")
    if v.shape != k.shape:
        raise ValueError(f"v must have the shape of k {tuple(k.shape)}, got {tuple(v.shape)}")
    channels = k.shape[-1]
    if decay.shape != (channels,):
        raise ValueError(f"decay must have shape ({channels},), got {tuple(decay.shape)}")
    if bonus.shape != (channels,):
        raise ValueError(f"bonus must have shape ({channels},), got {tuple(bonus.shape)}")


# (horizon, device, dtype) -> the constants below; a handful of tiny tensors per process.
_SCAN_CONSTANTS: dict[tuple[int, torch.device, torch.dtype], tuple[Tensor, Tensor, Tensor]] = {}


def _scan_constants(horizon: int, device: torch.device, dtype: torch.dtype) -> tuple[Tensor, Tensor, Tensor]:
    """Per-horizon constants of the closed form, built once per (horizon, device, dtype).

    Returns distance (T, T, 1) = max(|t - i| - 1, 0), is_self (T, T, 1) = [t == i] and
    scan_bias (2, T, T, 1): 0 where scan s (0 forward, 1 backward) sees key i from query t, else -inf.
    They are made outside inference mode and autograd so that one cached copy serves inference
    (`lerobot-eval` runs under `torch.inference_mode`) and training in the same process.
    """
    key = (horizon, device, dtype)
    if key not in _SCAN_CONSTANTS:
        with torch.inference_mode(False), torch.no_grad():
            position = torch.arange(horizon, device=device)
            offset = position[:, None] - position[None, :]  # (T query, T key): t - i
            distance = (offset.abs() - 1).clamp_min(0).to(dtype)[..., None]
            is_self = (offset == 0).to(dtype)[..., None]
            visible = torch.stack([offset >= 0, offset <= 0])[..., None]
            scan_bias = torch.zeros(visible.shape, dtype=dtype, device=device).masked_fill(
                ~visible, float("-inf")
            )
        _SCAN_CONSTANTS[key] = (distance, is_self, scan_bias)
    return _SCAN_CONSTANTS[key]


def bidirectional_wkv(k: Tensor, v: Tensor, decay: Tensor, bonus: Tensor) -> Tensor:
    """Sum of the forward and the time-reversed RWKV-4 WKV scans (paper Eq. 2-3).

    Args:
        k: keys, (B, T, C).
        v: values, (B, T, C).
        decay: per-channel decay w >= 0, (C,). The caller guarantees the sign (``TimeMixing``
            stores ``log w``); it is not checked here to keep the hot path free of host syncs.
        bonus: per-channel "current token" bonus u, (C,).

    Returns:
        (B, T, C) in the dtype of ``v``. Internally computed in at least float32, also under
        autocast, because the exponentials lose too much precision in half precision.
    """
    _check_inputs(k, v, decay, bonus)
    out_dtype = v.dtype
    compute_dtype = torch.promote_types(v.dtype, torch.float32)
    with torch.autocast(device_type=k.device.type, enabled=False):
        k, v = k.to(compute_dtype), v.to(compute_dtype)
        decay, bonus = decay.to(compute_dtype), bonus.to(compute_dtype)
        horizon = k.shape[1]
        distance, is_self, scan_bias = _scan_constants(horizon, k.device, compute_dtype)
        # w = inf (exp(log w) overflowed) would make the neighbour logit -(|t-i|-1) w = 0 * inf = NaN;
        # capped, every distance * w stays finite and the softmax limit is the same.
        decay = decay.clamp_max(torch.finfo(compute_dtype).max / max(horizon, 1))
        # (T, T, C): -(|t-i|-1) w off the diagonal (where distance = 0 * w = 0 on it), u on it.
        relative = torch.addcmul(is_self * bonus, distance, decay, value=-1)
        logits = relative + k.unsqueeze(1)  # (B, T query, T key, C)
        # Both scans in one softmax over keys: (B, 2 scans, T query, T key, C).
        weights = torch.softmax(logits.unsqueeze(1) + scan_bias, dim=3)
        out = (weights * v[:, None, None]).sum(dim=(1, 3))
    return out.to(out_dtype)
