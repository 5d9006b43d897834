"""Shared fixtures. Tests run offline, on the CPU, with an isolated ROS domain."""

from __future__ import annotations

import itertools
import os
import random

import numpy as np
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
# text encoders' ONNX exports (t3dp_core.models.text_encoder): shared by the workers and every node process a test
# starts, kept in the checkout (gitignored), not in the user's cache
os.environ.setdefault("T3DP_CACHE_DIR", os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                                     ".pytest_cache", "t3dp"))
# A ROS domain of its own per test run, and per pytest-xdist worker (``make test`` runs one per core): the node
# tests of two workers never hear each other. The run's base is drawn once (the workers inherit it through the
# environment, as they inherit everything the controller set) and each worker adds its index.
_base = int(os.environ.setdefault("T3DP_TEST_DOMAIN_BASE", str(random.Random(os.getpid()).randint(0, 99))))
_worker = os.environ.get("PYTEST_XDIST_WORKER")
if _worker:
    os.environ["ROS_DOMAIN_ID"] = str(1 + (_base + int(_worker.lstrip("gw"))) % 100)
else:
    os.environ.setdefault("ROS_DOMAIN_ID", str(1 + _base % 100))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
_worker_index = int(_worker.lstrip("gw")) if _worker else 0
_worker_count = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
_modules = itertools.count(1)


@pytest.fixture(scope="module", autouse=True)
def ros_domain_per_module():
    """A ROS domain of its own per test module too (the worker's domains never meet another worker's): a process an
    earlier module started that is still leaving the graph (a node shutting down, a subprocess in its last seconds,
    a twin publishing joint states) cannot publish into a later module's topics. Two fresh-clone runs had the first
    bridge test of tests/test_nodes.py see stale joint states although the file passes alone: such a leftover is
    the likely cause."""
    previous = os.environ["ROS_DOMAIN_ID"]
    os.environ["ROS_DOMAIN_ID"] = str(1 + (_base + _worker_index + _worker_count * next(_modules)) % 100)
    yield
    os.environ["ROS_DOMAIN_ID"] = previous


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


@pytest.fixture
def torch_one_thread():
    """One intra-op thread: the test models are tiny and OpenMP spinning on a busy 2-core box costs 10-20x."""
    import torch

    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(prev)


@pytest.fixture(scope="module")
def ctx():
    """An initialised rclpy context of its own per test module (the node and graph tests)."""
    import rclpy

    context = rclpy.Context()
    rclpy.init(context=context)
    yield context
    rclpy.shutdown(context=context)


#: Test files by how long they run (longest first, from ``--durations``): pytest-xdist's ``--dist loadfile
#: --no-loadscope-reorder`` (the Makefile) hands out whole files in collection order, so the long ones go first and
#: the short ones fill in at the end. xdist's default order, most tests first, left tests/test_install.py (three
#: tests, 90 s) to run alone at the end.
LONGEST_FIRST = ("test_train_pipeline.py", "test_sim_eval.py", "test_experiment.py", "test_install.py",
                 "test_graph.py", "test_up.py", "test_text_encoder.py", "test_runtime.py", "test_bench_soak.py",
                 "test_analysis.py", "test_bridge.py", "test_liveliness.py", "test_sim_demos.py")


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: each file keeps its own order
