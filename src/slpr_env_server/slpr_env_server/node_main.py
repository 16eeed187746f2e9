"""The `main()` both SLPR nodes share: rclpy set-up, a clear exit on a bad scene, spin, shutdown."""

from __future__ import annotations

from collections.abc import Callable

import rclpy
from rclpy.executors import Executor, ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.node import Node

from slpr_env_server.discovery import use_discovery_profile
from slpr_env_server.errors import SceneError


def run_node(name: str, make_node: Callable[[], Node], make_executor: Callable[[], Executor],
             args: list[str] | None = None) -> None:
    """Build the node (a SceneError exits with code 2 and the sentence), spin it until Ctrl-C or
    an external shutdown, then tear everything down."""
    use_discovery_profile()
    rclpy.init(args=args)
    try:
        node = make_node()
    except SceneError as error:
        print(f"{name}: {error}", flush=True)
        rclpy.try_shutdown()
        raise SystemExit(2) from None
    executor = make_executor()
    executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except rclpy_implementation.RCLError:
        # Ctrl-C (rclpy's handler shuts the context down) can land while the executor builds its
        # wait set, which then fails on the shut context: the same shutdown (seen in 2 of about
        # 40 benchmark runs), not a crash
        if rclpy.ok():
            raise
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
