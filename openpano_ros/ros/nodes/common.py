"""What the three nodes share: parameter tables, QoS profiles, diagnostics and main()."""
from __future__ import annotations

import gc
import sys
from collections.abc import Callable

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Header

from openpano_ros.core.pipeline.process_tuning import tune_for_large_frames


def declare_parameters(node: Node, table: dict) -> dict:
    """Declare every parameter with its description; returns name -> value ([] for unset lists)."""
    values = {}
    for name, (default, description) in table.items():
        descriptor = ParameterDescriptor(description=description)
        if isinstance(default, list) and not default:
            node.declare_parameter(name, Parameter.Type.STRING_ARRAY, descriptor)
        else:
            node.declare_parameter(name, default, descriptor)
        values[name] = get_parameter(node, name)
    return values


def get_parameter(node: Node, name: str):
    try:
        value = node.get_parameter(name).value
    except rclpy.exceptions.ParameterUninitializedException:
        return []
    return list(value) if isinstance(value, (list, tuple)) or type(value).__name__ == 'array' else value


def reliability_policy(name: str) -> ReliabilityPolicy:
    try:
        return {'reliable': ReliabilityPolicy.RELIABLE, 'best_effort': ReliabilityPolicy.BEST_EFFORT}[name]
    except KeyError:
        raise ValueError(f"reliability must be 'reliable' or 'best_effort', got {name!r}") from None


def qos(reliability: str = 'reliable', depth: int = 2, transient_local: bool = False) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(1, int(depth)),
                      reliability=reliability_policy(reliability),
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if transient_local else DurabilityPolicy.VOLATILE)


def now_ns(node: Node) -> int:
    return node.get_clock().now().nanoseconds


def key_values(values: dict) -> list[KeyValue]:
    """Diagnostic key/value pairs (None -> '')."""
    return [KeyValue(key=str(k), value='' if v is None else str(v)) for k, v in values.items()]


def diagnostic_array(node: Node, *statuses: DiagnosticStatus) -> DiagnosticArray:
    """A /diagnostics message of `statuses`, stamped now."""
    return DiagnosticArray(header=Header(stamp=node.get_clock().now().to_msg()), status=list(statuses))


def freeze_startup_objects() -> None:
    """Move everything alive now (modules, JIT code, the node's tables) out of the cyclic garbage
    collector's view, so a full collection scans only what came later. Measured in the stitcher
    under `bench-nodes`: full collections of 19-55 ms while rendering (they hold the GIL: the
    render thread and the callbacks stop), 0.3 ms after freezing. Frozen objects are never
    collected, so what is replaced later (a formation after a method change) is freed only by
    reference counting."""
    gc.collect()
    gc.freeze()


def run_node(factory: Callable[[], Node], args: list[str] | None = None) -> None:
    """main(): large-SHM Fast DDS profile, frame-friendly process settings, init, the node, its
    start-up objects frozen out of the garbage collector, spin until Ctrl-C, clean shutdown."""
    tune_for_large_frames()
    rclpy.init(args=args if args is not None else sys.argv)
    node = None
    executor = SingleThreadedExecutor()
    try:
        node = factory()
        freeze_startup_objects()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            executor.remove_node(node)
            node.destroy_node()
        executor.shutdown()
        rclpy.try_shutdown()
