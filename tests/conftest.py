"""Test-wide setup: an isolated ROS graph per test run and the repository's paths.

Every run gets a random ROS_DOMAIN_ID and localhost-only discovery, so parallel runs (and CI next
to a developer's session) never cross-talk, and its own table cache. Child processes inherit them
through os.environ.
"""
from __future__ import annotations

import os
import random
import sys
import tempfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
VENV = Path(sys.prefix)

os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(1, 100)))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
# The venv is the ament prefix (scripts/setup.sh installs the interfaces and the index there).
prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
if str(VENV) not in prefixes:
    os.environ["AMENT_PREFIX_PATH"] = os.pathsep.join([str(VENV), *prefixes])
os.environ["PATH"] = os.pathsep.join([str(VENV / "bin"), os.environ.get("PATH", "")])
# The run's own potential-table cache (slpr_env_server/table_cache.py), for the slpr commands it
# starts too: a test neither reads nor fills the user's ~/.cache/slpr.
os.environ["SLPR_CACHE_DIR"] = tempfile.mkdtemp(prefix="slpr-test-cache-")


@pytest.fixture(scope="session")
def repo() -> Path:
    return REPO


@pytest.fixture(scope="session")
def default_scene_path() -> Path:
    return REPO / "configs" / "scenes" / "engine-default.yaml"
