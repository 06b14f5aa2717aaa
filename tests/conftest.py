"""Shared fixtures: a per-session scenario cache and environments that always close."""

from __future__ import annotations

import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.ros_helpers import cav_namespaces


@pytest.fixture(scope="session", autouse=True)
def scenario_cache(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """Generate scenarios into a fresh folder for the test session (tests see generation too)."""
    folder = tmp_path_factory.mktemp("scenarios")
    previous = os.environ.get("CAV_SCENARIO_CACHE")
    os.environ["CAV_SCENARIO_CACHE"] = str(folder)
    yield folder
    if previous is None:
        os.environ.pop("CAV_SCENARIO_CACHE", None)
    else:
        os.environ["CAV_SCENARIO_CACHE"] = previous


@pytest.fixture
def make_pymarl_env():
    """Factory of :class:`IntersectionEnv` objects closed at teardown, even on failure."""
    from sim_bridge.config import EnvConfig
    from sim_bridge.env import IntersectionEnv

    created = []

    def factory(sumo_output_dir: Path | None = None, **kwargs):
        env = IntersectionEnv(EnvConfig.from_kwargs(**kwargs), sumo_output_dir=sumo_output_dir)
        created.append(env)
        return env

    yield factory
    for env in created:
        env.close()


@pytest.fixture
def clean_namespaces() -> Iterator[None]:
    """Whatever namespaces the test's runs leave (a killed launcher cannot clean up) go."""
    before = cav_namespaces()
    try:
        yield
    finally:
        for ns in cav_namespaces() - before:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
