"""Loading configs saved with field names the config no longer has: the flat names of before its
groups, and renamed fields.

Checkpoints written then have `"inference_backend": "torch"`, `"calibration": "group_kan"`,
`"target_pass_thread": true`, ... at the top level of `config.json` (and `train_config.json`). LeRobot parses a saved config with draccus, which
refuses unknown keys and does not allow a custom decoder for a policy config (a choice type). So the
old names stay accepted as hidden fields: `init=False` keeps them off the command line and out of
`--help`, draccus sets them after building the config, and `LegacyFlatFields.__setattr__` moves each
value to its new place (validating the group it lands in). They are never stored, and
`encode_without_legacy_fields` keeps them out of every config the plugin saves.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from draccus.parsers import encoding

# Old flat name -> its place today: a new name, or (group, field).
LEGACY_FIELDS: dict[str, tuple[str, ...]] = {
    "calibration": ("channel_calibration",),
    "target_pass_thread": ("no_grad_thread",),
    "cam_reduction": ("channel_affinity_reduction",),
    "inference_backend": ("inference", "backend"),
    "onnx_path": ("inference", "onnx_path"),
    "onnx_threads": ("inference", "onnx_threads"),
    "compile_model": ("inference", "torch_compile"),
    "compile_mode": ("inference", "torch_compile_mode"),
    "rtc_start_time": ("inference", "rtc_start_time"),
    **{
        f"depth_{name}": ("depth", name)
        for name in (
            "calibration_path", "calibration", "num_points", "sampling", "voxel_size_m", "use_rgb", "rgb_as_image",
            "min_valid_m", "max_empty_frames",
        )
    },
}


def _forwarding_setattr(self, name: str, value: Any) -> None:
    if name not in LEGACY_FIELDS:
        object.__setattr__(self, name, value)
        return
    if value is None:  # the dataclass default (nothing was saved under the old name)
        return
    *groups, field_name = LEGACY_FIELDS[name]
    owner = self
    for group in groups:
        owner = getattr(owner, group)
    setattr(owner, field_name, value)
    if groups:
        owner.__post_init__()


LegacyFlatFields = dataclasses.make_dataclass(
    "LegacyFlatFields",
    [(name, Any, dataclasses.field(default=None, init=False, repr=False, compare=False)) for name in LEGACY_FIELDS],
    namespace={
        "__setattr__": _forwarding_setattr,
        "__doc__": "Hidden fields that accept the flat names of old saved configs (see the module docstring).",
    },
)


def encode_without_legacy_fields(config, declared_type=None) -> dict[str, Any]:
    """draccus's encoding of a policy config (with its `type` key), without the hidden legacy fields."""
    encoded = encoding.encode_choice(config, declared_type or type(config))
    return {key: value for key, value in encoded.items() if key not in LEGACY_FIELDS}


def register_encoder(config_class: type) -> None:
    encoding.encode.register(config_class, encode_without_legacy_fields)
