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


def _free_block(count: int, lo: int = 30000, hi: int = 60000) -> int:
    """A base port with ``count`` consecutive ports free for UDP and TCP on 127.0.0.1."""
    import os
    import random
    import socket
    import time

    rng = random.Random(os.getpid() ^ int(time.time() * 1e6))
    for _ in range(500):
        base = rng.randrange(lo, hi - count)
        socks = []
        try:
            for p in range(base, base + count):
                for kind in (socket.SOCK_DGRAM, socket.SOCK_STREAM):
                    s = socket.socket(socket.AF_INET, kind)
                    socks.append(s)
                    s.bind(("127.0.0.1", p))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free port block")


def isolated_scenario(src: Path, dst_dir: Path, **overrides: str) -> Path:
    """Copy a scenario file and give it a private block of ports (UDP vehicles, TCP Zenoh, no GCS).

    ``overrides``: extra ``key = value`` lines (TOML literals) for [network].
    """
    import tomllib

    n = tomllib.loads(src.read_text())["formation"]["n"]
    n = max(n, 16)
    base = _free_block(3 * n + 3)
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
