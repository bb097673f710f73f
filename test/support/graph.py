"""An in-process ROS graph for the node tests: one context and executor, parameter overrides, stamps and
diagnostics read back."""
from __future__ import annotations

import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter

from openpano_ros.evaluation.node_bench import ExecutorThread
from support.waiting import waited


def overrides(values: dict) -> list[Parameter]:
    return [Parameter(k, value=v) for k, v in values.items()]


def stamp_of(msg) -> int:
    h = getattr(msg, 'header', msg)
    return h.stamp.sec * 1_000_000_000 + h.stamp.nanosec


class Graph:
    """One rclpy context, a single-threaded executor spun in a thread; nodes added by the test."""

    def __init__(self) -> None:
        self.ctx = rclpy.Context()
        self.ctx.init()
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.nodes = []
        self._spinning: ExecutorThread | None = None

    def add(self, node):
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def start(self) -> None:
        self._spinning = ExecutorThread(self.executor, self.ctx, 0.02)

    def wait_for(self, predicate, timeout: float) -> bool:
        return waited(predicate, timeout)

    def close(self) -> None:
        if self._spinning is not None:
            self._spinning.stop()
        for node in reversed(self.nodes):
            self.executor.remove_node(node)
            node.destroy_node()
        self.ctx.try_shutdown()
        self.executor.shutdown()


def diag_values(msg) -> dict:
    status = msg.status[0]
    return {kv.key: kv.value for kv in status.values} | {'_level': int.from_bytes(status.level, 'little')
                                                         if isinstance(status.level, bytes) else int(status.level),
                                                         '_name': status.name, '_message': status.message}


def black(image: np.ndarray) -> np.ndarray:
    return image.max(axis=-1) == 0
