"""One executable, two bring-ups: a node started with `managed:=true` is a lifecycle node that
lifecycle_msgs transitions drive (a lifecycle manager, `ros2 lifecycle set`, the launch file's
`managed` argument); without it the node configures and activates itself at construction.

A subclass implements four steps: `setup` (configure: load and check what the node needs, create
its publishers), `start` (activate: subscriptions, timers, threads), `stop` (deactivate: undo
`start`, keep what `setup` built) and `release` (cleanup: free it). A `setup` that fails with a
ValueError or OSError fails the configure transition with its one-line reason logged (and kept in
`transition_error`); unmanaged, the error propagates to run_node's one line and exit status 2.
What a successful `setup` built is frozen out of the garbage collector at once: a managed node
configures after its process froze its start-up objects (`run_node`), and the stitcher's freeze once
warm would otherwise run the first full collection of the rig's tables and kernels on its render
thread (120-180 ms measured: 1-2 groups lost).
"""
from __future__ import annotations

from collections.abc import Iterable

from rclpy.lifecycle import LifecycleNodeMixin, TransitionCallbackReturn
from rclpy.node import Node

from openpano_ros.core.pipeline.process_tuning import freeze_startup_objects
from openpano_ros.core.pipeline.settings import Setting
from openpano_ros.ros.nodes.common import declare_parameters


class ManagedNode(LifecycleNodeMixin, Node):
    """A Node whose lifecycle services exist only when `managed` (see module docstring)."""

    def __init__(self, name: str, table: Iterable[Setting], **kwargs) -> None:
        Node.__init__(self, name, **kwargs)
        self.p = declare_parameters(self, table)
        self.managed = bool(self.p['managed'])
        LifecycleNodeMixin.__init__(self, enable_communication_interface=self.managed)
        self.configured = self.active = False
        self.transition_error = ''
        if not self.managed:
            self._configure()
            self._activate()

    # steps of the subclass
    def setup(self) -> None: ...

    def start(self) -> None: ...

    def stop(self) -> None: ...

    def release(self) -> None: ...

    # transitions
    def _configure(self) -> None:
        try:
            self.setup()
        except BaseException:
            self.release()  # what a failed setup built so far
            raise
        freeze_startup_objects()
        self.configured = True

    def _activate(self) -> None:
        self.start()
        self.active = True

    def _deactivate(self) -> None:
        if self.active:
            self.active = False
            self.stop()

    def _cleanup(self) -> None:
        self._deactivate()
        if self.configured:
            self.configured = False
            self.release()

    def on_configure(self, state) -> TransitionCallbackReturn:
        try:
            self._configure()
        except (ValueError, OSError) as exc:
            self.transition_error = f'configure failed: {exc}'
            self.get_logger().error(self.transition_error)
            return TransitionCallbackReturn.FAILURE
        self.transition_error = ''
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state) -> TransitionCallbackReturn:
        self._activate()
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state) -> TransitionCallbackReturn:
        self._deactivate()
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state) -> TransitionCallbackReturn:
        self._cleanup()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state) -> TransitionCallbackReturn:
        self._cleanup()
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state) -> TransitionCallbackReturn:
        self._cleanup()
        return TransitionCallbackReturn.SUCCESS

    def destroy_node(self) -> None:
        """Clean up, then destroy the lifecycle state machine (rclpy's mixin has no call for it; it
        holds the node's handle, and with it the DDS participant, until the object is collected)
        and the node."""
        self._cleanup()
        self._state_machine.destroy_when_not_in_use()
        super().destroy_node()
