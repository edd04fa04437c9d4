"""The paper's reference numbers (Tables I-V), the only place they live in the project.

Values are copied from the paper (Chen, Ge, Wang, Zhang, "KAN We Flow? Advancing Robotic Manipulation
with 3D Flow Matching via KAN & RWKV"; project page https://1024ailab.github.io/KAN-We-Flow.github.io/),
Tables I-V, as (mean, std) pairs in percent (success), million parameters, GFLOPs, MB and milliseconds. The report quotes them next to our measurements, always labelled
"paper": nothing here is ever presented as a result of this code.
"""

PAPER = "KAN-We-Flow paper (RTX 3090, 10 demos, 3000 epochs, seeds 0/42/100)"

# Table I: SR (mean +- std over seeds) per benchmark column. Meta-World columns are difficulty tiers
# (the paper's tiers hold 21/4/4/5 tasks; LeRobot's groups hold 28/11/6/5, see `report.py`).
TABLE1_COLUMNS = (
    "adroit/hammer",
    "adroit/door",
    "adroit/pen",
    "dexart/laptop",
    "dexart/faucet",
    "dexart/toilet",
    "dexart/bucket",
    "metaworld/easy",
    "metaworld/medium",
    "metaworld/hard",
    "metaworld/very_hard",
)
_NA = None
TABLE1 = {
    "Diffusion Policy": (
        (48.0, 17.0),
        (50.0, 5.0),
        (25.0, 4.0),
        (69.0, 4.0),
        (23.0, 8.0),
        (58.0, 2.0),
        (46.0, 1.0),
        (50.7, 6.1),
        (11.0, 2.5),
        (5.25, 2.5),
        (22.0, 5.0),
    ),
    "BCRNN": (
        (8.0, 14.0),
        (0.0, 0.0),
        (8.0, 1.0),
        (29.0, 12.0),
        (26.0, 2.0),
        (38.0, 10.0),
        (24.0, 11.0),
        _NA,
        _NA,
        _NA,
        _NA,
    ),
    "IBC": (
        (0.0, 0.0),
        (0.0, 0.0),
        (10.0, 1.0),
        (1.0, 1.0),
        (7.0, 2.0),
        (15.0, 1.0),
        (0.0, 0.0),
        _NA,
        _NA,
        _NA,
        _NA,
    ),
    "DP3": (
        (100.0, 0.0),
        (65.0, 3.3),
        (42.3, 1.5),
        (78.0, 3.5),
        (32.0, 3.5),
        (75.3, 2.5),
        (29.0, 2.3),
        (88.3, 3.2),
        (45.5, 8.5),
        (33.7, 8.7),
        (42.0, 9.0),
    ),
    "Simple DP3": (
        (98.0, 2.0),
        (50.0, 2.3),
        (40.0, 1.3),
        (75.0, 2.3),
        (30.0, 2.0),
        (70.0, 2.0),
        (25.0, 1.3),
        (87.0, 2.0),
        (43.0, 7.0),
        (30.0, 6.0),
        (36.0, 6.0),
    ),
    "MambaPolicy": (
        (100.0, 0.0),
        (70.0, 1.0),
        (42.0, 2.3),
        (80.0, 1.0),
        (35.0, 2.0),
        (77.0, 1.0),
        (28.0, 1.0),
        (89.0, 1.0),
        (46.0, 7.5),
        (34.3, 9.3),
        (43.0, 8.0),
    ),
    "Adaflow": (
        (45.0, 11.0),
        (27.0, 6.0),
        (18.0, 6.0),
        _NA,
        _NA,
        _NA,
        _NA,
        (50.4, 7.0),
        (14.0, 6.0),
        (8.0, 5.0),
        (25.0, 6.0),
    ),
    "FlowPolicy": (
        (100.0, 0.0),
        (62.0, 5.0),
        (55.0, 13.0),
        (81.0, 1.0),
        (34.0, 4.0),
        (77.0, 3.0),
        (30.0, 3.3),
        (85.0, 3.3),
        (59.0, 8.0),
        (42.0, 5.0),
        (53.0, 6.0),
    ),
    "MP1": (
        (100.0, 0.0),
        (69.0, 2.0),
        (58.0, 5.0),
        _NA,
        _NA,
        _NA,
        _NA,
        (88.2, 1.1),
        (68.0, 3.1),
        (58.1, 5.0),
        (67.2, 2.7),
    ),
    "KAN-We-Flow": (
        (100.0, 0.0),
        (83.0, 2.0),
        (68.0, 2.5),
        (85.0, 2.5),
        (42.5, 2.5),
        (82.0, 2.0),
        (35.0, 2.3),
        (92.0, 1.0),
        (72.0, 1.3),
        (63.3, 1.3),
        (71.3, 1.0),
    ),
}

# Table II: inference time per chunk in ms (mean +- std), RTX 3090.
TABLE2_COLUMNS = (
    "adroit/hammer",
    "adroit/door",
    "adroit/pen",
    "metaworld/easy",
    "metaworld/medium",
    "metaworld/hard",
    "metaworld/very_hard",
)
TABLE2 = {
    "DP3": (
        (129.5, 13.9),
        (141.3, 14.0),
        (130.0, 10.2),
        (130.0, 10.5),
        (132.0, 10.3),
        (130.0, 10.5),
        (135.0, 10.5),
    ),
    "Simple DP3": (
        (103.1, 11.4),
        (111.3, 10.2),
        (115.0, 3.0),
        (91.9, 8.6),
        (98.3, 9.1),
        (101.3, 9.7),
        (103.8, 10.2),
    ),
    "FlowPolicy": (
        (15.3, 1.1),
        (13.2, 4.0),
        (20.0, 0.6),
        (12.0, 1.4),
        (12.2, 1.5),
        (13.5, 1.4),
        (14.5, 1.6),
    ),
    "KAN-We-Flow": (
        (9.5, 2.3),
        (8.0, 2.5),
        (10.1, 0.3),
        (10.1, 1.0),
        (6.7, 0.1),
        (10.3, 1.1),
        (11.8, 1.1),
    ),
}

# Table III: parameters (M), FLOPs (G), GPU memory (MB), and SR on three hard Meta-World tasks.
TABLE3_TASKS = ("stick-pull-v3", "disassemble-v3", "pick-out-of-hole-v3")
TABLE3 = {
    "DP3": {
        "params_m": 255.1,
        "gflops": 0.3,
        "gpu_mb": 996.1,
        "sr": (82.6, 75.0, 45.0),
    },
    "FlowPolicy": {
        "params_m": 255.5,
        "gflops": 0.4,
        "gpu_mb": 980.2,
        "sr": (83.4, 78.5, 47.5),
    },
    "MambaPolicy": {
        "params_m": 47.9,
        "gflops": 0.03,
        "gpu_mb": 137.7,
        "sr": (86.7, 81.7, 48.3),
    },
    "KAN-We-Flow": {
        "params_m": 33.6,
        "gflops": 0.03,
        "gpu_mb": 101.2,
        "sr": (90.2, 87.5, 52.5),
    },
}

# Table IV: component ablation on Adroit-Pen (the caption says Door; the column header says Pen),
# (SR1, SR3, SR5) as (mean, std). Keys are the benchmark arms that reproduce each row.
TABLE4_TASK = "adroit/pen"
TABLE4 = {
    "baseline": ((59.5, 1.5), (51.5, 1.3), (45.5, 2.5)),
    "tm": ((62.0, 1.3), (52.5, 2.3), (48.3, 1.3)),
    "tm_cm": ((64.3, 2.0), (55.5, 2.0), (50.5, 0.3)),
    "tm_gkan": ((65.0, 3.3), (58.3, 1.3), (53.3, 2.3)),
    "cm_gkan": ((65.5, 2.3), (58.0, 1.5), (54.0, 2.0)),
    "kanweflow": ((68.0, 2.5), (61.3, 1.0), (56.5, 1.5)),
}

# Table V: replacements inside the RWKV-KAN block on Adroit-Door, (SR1, SR3, SR5). Mamba rows have no
# arm here (no Mamba mixer in this project); they are quoted for completeness.
TABLE5_TASK = "adroit/door"
TABLE5 = {
    "conv_mixer": ((66.5, 2.5), (59.3, 3.0), (55.0, 3.0)),
    "attention_mixer": ((68.0, 5.0), (61.3, 2.0), (58.3, 2.3)),
    "Mamba-V1 (no arm)": ((70.5, 1.5), (65.5, 3.5), (62.3, 2.0)),
    "Mamba-V2 (no arm)": ((71.3, 1.0), (67.5, 2.0), (64.3, 1.0)),
    "kan_calibration": ((81.0, 0.5), (76.0, 0.5), (70.5, 0.5)),
    "mlp_calibration": ((80.3, 1.3), (75.0, 1.0), (69.5, 1.5)),
    "kanweflow": ((83.0, 2.0), (78.3, 1.3), (72.0, 3.0)),
}

# Which Table I-III row an arm of this benchmark is compared with.
ARM_TO_PAPER_METHOD = {
    "kanweflow": "KAN-We-Flow",
    "flowpolicy": "FlowPolicy",
    "diffusion": "Diffusion Policy",
}


def table1_value(method: str, column: str):
    """(mean, std) of `method` in Table I's `column`, or None where the paper has no number."""
    row = TABLE1.get(method)
    return None if row is None else row[TABLE1_COLUMNS.index(column)]
