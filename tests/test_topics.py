"""The zenoh configs the services open their sessions with."""

from __future__ import annotations

import json

import pytest

from services.topics import zenoh_config


def _shm(cfg: object) -> dict[str, object]:
    out: dict[str, object] = json.loads(cfg.get_json("transport/shared_memory"))  # type: ignore[attr-defined]
    return out


def test_the_shared_memory_pool_is_sized_when_asked() -> None:
    default = _shm(zenoh_config("client", connect=["tcp/127.0.0.1:7447"]))
    assert default["enabled"] is True
    assert default["transport_optimization"]["pool_size"] == 16 << 20  # type: ignore[index]
    big = _shm(zenoh_config("client", connect=["tcp/127.0.0.1:7447"], shm_pool_bytes=118 << 20))
    assert big["transport_optimization"]["pool_size"] == 118 << 20  # type: ignore[index]
    off = _shm(zenoh_config("client", connect=["tcp/127.0.0.1:7447"], shm=False, shm_pool_bytes=1 << 30))
    assert off["enabled"] is False


def test_a_pool_too_small_is_refused() -> None:
    with pytest.raises(ValueError, match="at least 1 MiB"):
        zenoh_config("client", connect=["tcp/127.0.0.1:7447"], shm_pool_bytes=4096)
