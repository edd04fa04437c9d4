"""Named network widths, narrower than `KANWeFlowConfig`'s defaults (the paper's: 33.6M parameters).

Each preset maps a backbone (the config's `backbone`: "rwkv_kan" or "unet") to the width fields it sets:

    KANWeFlowConfig(**WIDTH_PRESETS["small"]["rwkv_kan"])

or the same as `lerobot-train` flags (`policy_flags("small")`):
`--policy.down_dims=[128,256,512] --policy.blocks_per_stage=1 --policy.pointcloud_hidden_dims=[32,64,128]`.

- small: 6.2M parameters with the RWKV-KAN backbone, so a CPU trains enough steps in minutes
  (examples/demo.py); on 1024-point clouds the point encoder is most of a training step, so it is
  narrowed too.
- cpu: small's denoiser with the paper's point encoder.
- quick: a network that trains and acts in seconds on a CPU, to check that a command runs end to end.
- tiny: quick's denoiser with a coarser KAN grid and the paper's point encoder.
"""

WIDTH_PRESETS: dict[str, dict[str, dict]] = {
    "small": {
        "rwkv_kan": {
            "down_dims": (128, 256, 512),
            "blocks_per_stage": 1,
            "pointcloud_hidden_dims": (32, 64, 128),
        },
        "unet": {"unet_down_dims": (128, 256, 512), "pointcloud_hidden_dims": (32, 64, 128)},
    },
    "cpu": {
        "rwkv_kan": {"down_dims": (128, 256, 512), "blocks_per_stage": 1},
        "unet": {"unet_down_dims": (128, 256, 512)},
    },
    "quick": {
        "rwkv_kan": {
            "down_dims": (32, 64, 128),
            "blocks_per_stage": 1,
            "time_embed_dim": 32,
            "pointcloud_hidden_dims": (16, 32, 64),
        },
        "unet": {
            "unet_down_dims": (32, 64, 128),
            "time_embed_dim": 32,
            "pointcloud_hidden_dims": (16, 32, 64),
        },
    },
    "tiny": {
        "rwkv_kan": {
            "down_dims": (32, 64, 128),
            "blocks_per_stage": 1,
            "time_embed_dim": 32,
            "kan_grid_size": 3,
        },
        "unet": {"unet_down_dims": (32, 64, 128), "time_embed_dim": 32},
    },
}


def policy_flags(preset: str, backbone: str = "rwkv_kan") -> list[str]:
    """The preset's widths as `lerobot-train` flags, each value written as draccus parses it."""
    if preset not in WIDTH_PRESETS:
        raise ValueError(f"preset: expected one of {sorted(WIDTH_PRESETS)}, got {preset!r}")
    if backbone not in WIDTH_PRESETS[preset]:
        raise ValueError(f"backbone: expected one of {sorted(WIDTH_PRESETS[preset])}, got {backbone!r}")
    return [
        f"--policy.{key}="
        + ("[" + ",".join(map(str, value)) + "]" if isinstance(value, tuple) else str(value))
        for key, value in WIDTH_PRESETS[preset][backbone].items()
    ]
