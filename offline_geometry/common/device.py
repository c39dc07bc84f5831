"""`--device cpu|cuda[:N]|auto` for training, inference and the SDF fits: the choice and
its check, without importing torch until a device is picked (a CLI's `--help` stays fast)."""

from __future__ import annotations

DEVICES = ("auto", "cpu", "cuda")  # and cuda:N


class DeviceError(ValueError):
    """A device that this machine or this torch build does not have."""


def pick_device(name: str | None):
    """`auto` (the default): CUDA when torch sees a GPU, else the CPU. `cuda` / `cuda:N`
    where there is none is refused with the reason, never silently run on the CPU."""
    import torch

    name = (name or "auto").strip().lower()
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda" or name.startswith("cuda:"):
        if not torch.cuda.is_available():
            why = "this torch build has no CUDA" if torch.version.cuda is None else "no GPU visible"
            raise DeviceError(
                f"--device {name}: {why} (torch {torch.__version__}); use cpu or auto"
            )
        idx = int(name.split(":")[1]) if ":" in name else 0
        if idx >= torch.cuda.device_count():
            raise DeviceError(f"--device {name}: only {torch.cuda.device_count()} GPU(s)")
        return torch.device(name)
    raise DeviceError(f"--device {name!r}: expected one of auto, cpu, cuda, cuda:N")


def add_device_argument(ap) -> None:
    ap.add_argument(
        "--device",
        default="auto",
        help="cpu, cuda, cuda:N or auto (CUDA when torch sees a GPU; default)",
    )
