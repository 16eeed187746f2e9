"""Helpers for tests that talk to real ROS processes over DDS (no mocks of ROS)."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

PEERS = Path(__file__).resolve().parent / "peers"


@contextmanager
def ros_node(name: str) -> Iterator[tuple[Node, SingleThreadedExecutor]]:
    """An rclpy node in its own context, torn down afterwards even when the test fails."""
    context = rclpy.Context()
    rclpy.init(context=context)
    node = Node(name, context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        yield node, executor
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)


def spin_until(executor: SingleThreadedExecutor, done: Callable[[], bool], timeout_s: float,
               on_tick: Callable[[], None] | None = None) -> bool:
    """Spin until `done()` is true or the timeout passes; `on_tick` runs between spins."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if done():
            return True
        if on_tick is not None:
            on_tick()
        executor.spin_once(timeout_sec=0.05)
    return done()


@contextmanager
def process(args: list[str], **kwargs) -> Iterator[subprocess.Popen]:
    """A child process (inherits the test's ROS_DOMAIN_ID); killed on exit if still running."""
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ), **kwargs)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def peer(script: str, *args: str) -> list[str]:
    """Command line for one of the test-side peer scripts in tests/peers/."""
    return [sys.executable, str(PEERS / script), *args]
