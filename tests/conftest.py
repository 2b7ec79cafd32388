"""Shared pytest fixtures."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"


@pytest.fixture(scope="session")
def scenario_dir() -> Path:
    """The repository's scenarios/ folder."""
    return SCENARIOS


def isolated_scenario(src: Path, dst_dir: Path, **overrides: str) -> Path:
    """Copy a scenario file and give it a private block of ports (UDP vehicles, TCP Zenoh, no GCS).

    ``overrides``: extra ``key = value`` lines (TOML literals) for [network].
    """
    import tomllib

    n = tomllib.loads(src.read_text())["formation"]["n"]
    n = max(n, 16)
    from loadshare.plant.testing import free_port_block

    base = free_port_block(3 * n + 3, lo=30000, hi=60000, tcp=True)
    lines = [
        "",
        "[network]",
        f"offboard_base_port = {base}",
        f"local_base_port = {base + n + 1}",
        f"zenoh_base_port = {base + 2 * n + 2}",
        "gcs_port = 0",
    ] + [f"{k} = {v}" for k, v in overrides.items()]
    dst = dst_dir / src.name
    dst.write_text(src.read_text() + "\n".join(lines) + "\n")
    return dst
