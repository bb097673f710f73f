"""What the three nodes share: parameter tables, QoS profiles, diagnostics and main()."""
from __future__ import annotations

import copy
import os
import re
import sys
import traceback
from collections.abc import Callable, Iterable
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import NameValidationException, ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.utilities import ok, try_shutdown  # what rclpy re-exports (without __all__)
from std_msgs.msg import Header

from openpano_ros.core.pipeline.process_tuning import freeze_startup_objects, tune_for_large_frames
from openpano_ros.core.pipeline.settings import Setting

ARRAY_TYPES = {str: Parameter.Type.STRING_ARRAY, int: Parameter.Type.INTEGER_ARRAY,
               float: Parameter.Type.DOUBLE_ARRAY, bool: Parameter.Type.BOOL_ARRAY}


def descriptor(setting: Setting) -> ParameterDescriptor:
    """Description, read-only unless runtime-changeable, the allowed strings and a number range."""
    notes = []
    allowed = setting.allowed()
    if allowed:
        notes.append(f"one of: {', '.join(a or repr(a) for a in allowed)}")  # '' shown as ''
    if setting.length is not None:
        notes.append(f'{setting.length} values')
    d = ParameterDescriptor(description=setting.description, read_only=not setting.runtime,
                            additional_constraints='; '.join(notes), dynamic_typing=setting.numeric_choices)
    kind = setting.element if setting.kind is list else setting.kind
    if setting.low is not None and setting.high is not None and kind in (int, float):
        if kind is int:
            d.integer_range = [IntegerRange(from_value=int(setting.low), to_value=int(setting.high), step=0)]
        else:
            d.floating_point_range = [FloatingPointRange(from_value=float(setting.low),
                                                         to_value=float(setting.high), step=0.0)]
    return d


def declare_parameters(node: Node, table: Iterable[Setting]) -> dict:
    """Declare every parameter with a value, a type and its descriptor; returns name -> value,
    each checked against its setting (a bad value raises ValueError naming the parameter).

    An empty list cannot carry its element type in rclpy (it would be a byte array), so such a
    parameter is declared typed and writable and, when no override gave it a value, set to a typed
    empty list; then it gets its own descriptor (read-only where it is not runtime-changeable).
    `ros2 param dump/get` then work for it."""
    values = {}
    for setting in table:
        d = descriptor(setting)
        if setting.default == []:
            array = ARRAY_TYPES[setting.element or str]
            d.type = array.value
            writable = copy.copy(d)
            writable.read_only = False
            node.declare_parameter(setting.name, array, writable)
            if node.get_parameter_or(setting.name).type_ == Parameter.Type.NOT_SET:
                node.set_parameters([Parameter(setting.name, array, [])])
            node.set_descriptor(setting.name, d)
        else:
            node.declare_parameter(setting.name, setting.default, d)
        values[setting.name] = setting.check(get_parameter(node, setting.name), f'parameter {node.get_name()}')
    return values


def get_parameter(node: Node, name: str):
    value: Any = node.get_parameter(name).value  # a parameter's value is of its declared type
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


def clock_started(node: Node) -> bool:
    """False while the node's clock reads zero: with use_sim_time, before the first /clock."""
    return node.get_clock().now().nanoseconds > 0


def key_values(values: dict) -> list[KeyValue]:
    """Diagnostic key/value pairs (None -> '')."""
    return [KeyValue(key=str(k), value='' if v is None else str(v)) for k, v in values.items()]


def diagnostic_array(node: Node, *statuses: DiagnosticStatus) -> DiagnosticArray:
    """A /diagnostics message of `statuses`, stamped now."""
    return DiagnosticArray(header=Header(stamp=node.get_clock().now().to_msg()), status=list(statuses))


def startup_error(exc: Exception) -> str:
    """One line for what stopped a node from starting (rclpy's name errors add a caret line, rcl's
    errors the C source locations)."""
    lines = str(exc).splitlines()[:2 if isinstance(exc, NameValidationException) else None]
    text = re.sub(r', at /\S+:\d+', '', ' '.join(line.strip() for line in lines)) or repr(exc)
    known = (ValueError, OSError, NameValidationException, ParameterException)
    return text if isinstance(exc, known) else f'{type(exc).__name__}: {text}'


def destroy_half_built(exc: BaseException) -> None:
    """Destroy the node whose constructor raised `exc` (the innermost ``self`` of its traceback that
    is one): with its own destroy_node, or rclpy's where the subclass's parts do not exist yet."""
    nodes = [frame.f_locals.get('self') for frame, _ in traceback.walk_tb(exc.__traceback__)]
    node = next((n for n in reversed(nodes) if isinstance(n, Node)), None)
    if node is None:
        return
    for destroy in (type(node).destroy_node, Node.destroy_node):
        try:
            destroy(node)
            return
        except AttributeError:  # a part not built; with rclpy's own: no handle, so no participant
            continue


def run_node(factory: Callable[[], Node], args: list[str] | None = None) -> None:
    """main(): large-SHM Fast DDS profile, frame-friendly process settings, init, the node, its
    start-up objects frozen out of the garbage collector, spin until Ctrl-C, clean shutdown. A node
    that cannot start (bad argument, parameter, calibration or topic name) prints one line and exits
    with status 2 (OPENPANO_DEBUG=1 shows the traceback); Ctrl-C before it started exits with 130.
    Both leave through os._exit: what the half-built node started (job processes, the threads
    waiting on them) must not hold the exit; the half-built node itself is destroyed first, or its
    DDS participant's shared-memory segment would outlive the process."""
    startup_warnings = tune_for_large_frames()
    node = None
    executor = None
    exit_status = None
    stopped: BaseException | None = None
    try:
        rclpy.init(args=args if args is not None else sys.argv)
        executor = SingleThreadedExecutor()
        node = factory()
        for warning in startup_warnings:
            node.get_logger().warning(warning)
        freeze_startup_objects()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException) as exc:
        exit_status = 130 if node is None else None
        stopped = exc
    except Exception as exc:
        stopped = exc
        if node is None and not os.environ.get('OPENPANO_DEBUG'):
            print(f'{getattr(factory, "__name__", "node")}: error: {startup_error(exc)}', file=sys.stderr, flush=True)
            exit_status = 2
        elif not (isinstance(exc, RuntimeError) and not ok()):  # RCLError: Ctrl-C between two spins
            raise
    finally:
        if node is not None:
            if executor is not None:  # made before the node
                executor.remove_node(node)
            node.destroy_node()
        elif stopped is not None:
            destroy_half_built(stopped)
        if executor is not None:
            executor.shutdown()
        try_shutdown()
    if exit_status is not None:
        sys.stdout.flush()
        os._exit(exit_status)
