"""The benchmarks' widths by arm family (`Arm.family`): the plugin's presets for its two backbones
(`lerobot_kanweflow.width_presets`), and the Diffusion Policy baseline's widths beside them, reduced alike
so that a comparison at a preset stays even."""

from lerobot_kanweflow.width_presets import WIDTH_PRESETS

# The `smoke` scale.
TINY_WIDTHS = {
    **WIDTH_PRESETS["tiny"],
    "diffusion": {"down_dims": (32, 64, 128), "diffusion_step_embed_dim": 32, "num_inference_steps": 10},
}
# The `cpu` scale.
CPU_WIDTHS = {**WIDTH_PRESETS["cpu"], "diffusion": {"down_dims": (128, 256, 512)}}
# examples/demo.py's network: the `objective` and `curves` scales, the speed measurements' demo widths.
DEMO_WIDTHS = dict(WIDTH_PRESETS["small"])
# The speed measurements' --quick.
QUICK_WIDTHS = {
    **WIDTH_PRESETS["quick"],
    "diffusion": {"down_dims": (32, 64, 128), "vision_backbone": "resnet18"},
}
