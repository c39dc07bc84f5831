"""The installed version, for every command's `--version`."""

from __future__ import annotations


def version() -> str:
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        return dist_version("skyline-gimbal")
    except PackageNotFoundError:  # run from a checkout that was never installed
        return "unknown (not installed)"


def add_version_argument(parser, prog: str) -> None:
    parser.add_argument("--version", action="version", version=f"{prog} {version()}")
