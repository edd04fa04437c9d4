"""Command-line values the benchmarks share: comma lists and the device."""


def comma_list(value: str | None, flag: str, cast=str) -> list | None:
    """The items of a comma-separated flag value, each `cast`; None for None; SystemExit naming `flag`
    for an empty list or an item `cast` rejects."""
    if value is None:
        return None
    items = [v.strip() for v in value.split(",") if v.strip()]
    if not items:
        raise SystemExit(f"{flag}: expected a comma-separated list, got {value!r}")
    try:
        return [cast(v) for v in items]
    except ValueError:
        raise SystemExit(f"{flag}: expected a comma list of {cast.__name__}s, got {value!r}") from None


def check_device(device: str) -> None:
    import torch

    if device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit(f"--device={device}: CUDA is not available on this machine; use --device=cpu")
    if not (device == "cpu" or device.startswith("cuda") or device == "mps"):
        raise SystemExit(f"--device: expected cpu, cuda[:i] or mps, got {device!r}")
