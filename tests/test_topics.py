"""The zenoh configs the services open their sessions with."""

from __future__ import annotations

import json

import pytest

from services.live.topics import zenoh_config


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


def test_the_replays_pool_is_eight_steps_and_fits_in_dev_shm() -> None:
    import logging

    from services.errors import ServiceError
    from services.live.replay import shm_pool_mb

    log = logging.getLogger("test")
    step = 10 * 640 * 480 * 5  # the default rig: 15.4 MB a time step
    assert shm_pool_mb(None, step, 24 << 30, log) == 118  # ceil(8 steps) in MiB
    assert shm_pool_mb(None, 1000, 24 << 30, log) == 16  # never below zenoh's default
    assert shm_pool_mb(None, step, None, log) == 118  # /dev/shm unknown: as asked
    assert shm_pool_mb(None, step, 64 << 20, log) == 32  # docker's default 64 MB: half of it
    assert shm_pool_mb(None, step, 8 << 20, log) == 16
    assert shm_pool_mb(300, step, 1 << 30, log) == 300
    with pytest.raises(ServiceError, match="only 64 MiB free"):
        shm_pool_mb(300, step, 64 << 20, log)
