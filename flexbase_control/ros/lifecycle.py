# SPDX-License-Identifier: BSD-3-Clause
"""Managed (lifecycle) nodes: the node side every flexbase_control node shares, and the client side.

The node side, :class:`ManagedNode`, is an ``rclpy.lifecycle.LifecycleNode`` whose subclasses
write four plain methods instead of the transition callbacks:

- ``configure()``: declare and validate the parameters, load the model, create the publishers,
  subscriptions and timers; raise NodeStartError (or anything else) to refuse. A refused
  configure releases whatever it had made, forgets the parameters it declared and leaves the
  node *unconfigured*; the reason is logged (an error line, which ``flexbase-lifecycle`` shows
  as the answer's reason) and kept in ``lifecycle_failure``.
- ``activate()`` / ``deactivate()``: start and stop the node's work (raise to refuse);
- ``release()``: free what ``configure()`` made beyond the node's own entities, which the base
  class destroys itself: every publisher, subscription, timer, client, service and waitable
  created during configure, and the parameter callbacks added then.

*cleanup* and *shutdown* release everything, so that a node can be configured again (after a
cleanup) with the parameters of its file, as read at the start. ``autostart`` (read from the
parameter overrides before anything is declared; the schema declares it with the rest) makes
the constructor configure and activate the node at once, as before the nodes were managed; a
configure that fails then ends the process (NodeStartError, exit code 2).

The client side, :class:`LifecycleClient`, is what ``ros2 lifecycle`` does (ros2cli is not on
PyPI): get a node's state, list its available transitions, trigger one, list the managed nodes.
"""

from __future__ import annotations

import gc
import time
import traceback
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from lifecycle_msgs.srv import ChangeState, GetAvailableTransitions, GetState
from rcl_interfaces.msg import Log
from rclpy.executors import SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from flexbase_control.ros.common import NodeStartError

SUCCESS, FAILURE = TransitionCallbackReturn.SUCCESS, TransitionCallbackReturn.FAILURE
#: the transitions by the labels a client asks for them with (``ros2 lifecycle set`` names them so; every
#: primary state's shutdown transition is labelled ``shutdown``)
TRANSITIONS = ("configure", "activate", "deactivate", "cleanup", "shutdown")
#: a finalized node serves its executor this long before the process ends, s
FINALIZED_LINGER_S = 0.5
#: how long a client waits for a transition's answer by default, s: a configure may compile the laws' kernels
TRANSITION_TIMEOUT_S = 180.0
#: how the log levels of /rosout are numbered (rcl_interfaces/msg/Log)
_LOG_WARN = Log.WARN


def freeze_start_up_objects() -> None:
    """Collect once, then leave every object alive now out of the cyclic garbage collector's later passes.

    A node's start-up leaves 100,000 to 200,000 objects that live as long as it does (modules, the model, the
    compiled kernels, message types). A full pass of the collector walks them all, about 60 ms on an AMD
    EPYC, and stops every thread of the process meanwhile: once the loops run, the first such pass came
    in the controller's 3 kHz loop (docs/performance.md). Frozen, they are not walked again; what the
    loops allocate later is collected as before.
    """
    gc.collect()
    gc.freeze()


def autostart_override(node: Any, default: bool = True) -> bool:
    """The ``autostart`` parameter as the parameter file or command line gives it, before it is declared.

    It decides whether the node configures itself at all, so it cannot wait for configure's
    declarations; configure declares it with the schema (read-only) so that it is listed and checked.
    """
    override = getattr(node, "_parameter_overrides", {}).get("autostart")
    if override is None:
        return default
    value = override.value
    if not isinstance(value, bool):
        raise NodeStartError(f"autostart: expected true or false, got {value!r}")
    return value


def forget_parameters(node: Any, names: Iterable[str]) -> None:
    """Undeclare parameters, the read-only ones too.

    rclpy refuses to undeclare a read-only parameter, but a node that is cleaned up must be able to
    declare every parameter again at its next configure (from the file's values, which rclpy keeps
    as overrides).
    """
    for name in names:
        node._parameters.pop(name, None)
        node._descriptors.pop(name, None)


def _refusing_unknown_transitions(callback: Any, logger: Any) -> Any:
    """The change_state service's callback, answering success False where rclpy would raise."""

    def guarded(request: ChangeState.Request, response: ChangeState.Response) -> ChangeState.Response:
        try:
            return callback(request, response)
        except _rclpy.RCLError as exc:
            logger.warning(f"transition {request.transition.label or request.transition.id} refused: "
                           f"not possible from this state ({exc})")
            response.success = False
            return response

    return guarded


@dataclass
class _Entities:
    """What a node had before configure: the difference afterwards is configure's to release."""

    publishers: set
    subscriptions: set
    timers: set
    clients: set
    services: set
    waitables: set
    parameters: set
    parameter_callbacks: list

    @classmethod
    def of(cls, node: Any) -> _Entities:
        """The node's entities now."""
        return cls(set(node.publishers), set(node.subscriptions), set(node.timers), set(node.clients),
                   set(node.services), set(node.waitables), set(node._parameters),
                   list(node._on_set_parameters_callbacks))


class ManagedNode(LifecycleNode):
    """A lifecycle node whose subclasses implement configure, activate, deactivate and release.

    See the module docstring. ``lifecycle_state`` is the current state's label; ``lifecycle_failure``
    the reason the last transition was refused ('' if it was not).
    """

    def __init__(self, node_name: str, **kwargs: Any):
        super().__init__(node_name, **kwargs)
        self.lifecycle_failure = ""
        self._before: _Entities | None = None
        self.configured = False
        # rclpy's change_state service raises, and so ends the process, for a transition id the current state
        # does not have: a wrong transition must be refused through the service instead
        service = self._service_change_state
        service.callback = _refusing_unknown_transitions(service.callback, self.get_logger())

    # ------------------------------------------------------------------ what subclasses write
    def configure(self) -> None:
        """Read the parameters, load the model, create the interfaces (raise to refuse)."""

    def activate(self) -> None:
        """Start the node's work (raise to refuse)."""

    def deactivate(self) -> None:
        """Stop the node's work (raise to refuse)."""

    def release(self) -> None:
        """Free what configure made beyond the node's own entities (I/O nodes, threads, files)."""

    # ------------------------------------------------------------------ start
    def autostart(self) -> None:
        """Configure and activate now if ``autostart`` is true; NodeStartError (the reason) if either fails."""
        if not autostart_override(self):
            self.get_logger().info("autostart is false: waiting in unconfigured for a configure transition")
            return
        if self.trigger_configure() != SUCCESS:
            raise NodeStartError(self.lifecycle_failure or "configure failed")
        if self.trigger_activate() != SUCCESS:
            reason = self.lifecycle_failure or "activate failed"
            self.close()
            raise NodeStartError(reason)

    @property
    def lifecycle_state(self) -> str:
        """The label of the current state: unconfigured, inactive, active, finalized (or a transition)."""
        return self._state_machine.current_state[1]

    @property
    def finalized(self) -> bool:
        """Whether the node was shut down through its life cycle (the process should end)."""
        return self.lifecycle_state == "finalized"

    # ------------------------------------------------------------------ the transitions
    def _refused(self, transition: str, exc: BaseException) -> TransitionCallbackReturn:
        if isinstance(exc, NodeStartError):
            reason = str(exc)
        else:  # a bug, not a bad parameter: keep where it happened
            reason = f"{type(exc).__name__}: {exc}"
            self.get_logger().debug(traceback.format_exc())
        self.lifecycle_failure = reason
        self.get_logger().error(f"{transition} refused: {reason}")
        return FAILURE

    def on_configure(self, state: Any) -> TransitionCallbackReturn:
        """configure(); on a failure everything it made is released and the node stays unconfigured."""
        self.lifecycle_failure = ""
        self._before = _Entities.of(self)
        try:
            self.configure()
        except Exception as exc:
            result = self._refused("configure", exc)
            self._release_all()
            return result
        self.configured = True
        self.get_logger().info("configured (inactive)")
        return super().on_configure(state)

    def on_activate(self, state: Any) -> TransitionCallbackReturn:
        """activate(), then the lifecycle publishers are enabled."""
        self.lifecycle_failure = ""
        freeze_start_up_objects()
        try:
            self.activate()
        except Exception as exc:
            return self._refused("activate", exc)
        result = super().on_activate(state)
        self.get_logger().info("activated")
        return result

    def on_deactivate(self, state: Any) -> TransitionCallbackReturn:
        """deactivate(), then the lifecycle publishers are disabled."""
        self.lifecycle_failure = ""
        try:
            self.deactivate()
        except Exception as exc:
            return self._refused("deactivate", exc)
        result = super().on_deactivate(state)
        self.get_logger().info("deactivated (inactive)")
        return result

    def on_cleanup(self, state: Any) -> TransitionCallbackReturn:
        """Release everything configure made; the node is unconfigured and can be configured again."""
        self.lifecycle_failure = ""
        self._release_all()
        gc.unfreeze()  # what configure made and release let go of may hold reference cycles: collectable again
        self.get_logger().info("cleaned up (unconfigured)")
        return super().on_cleanup(state)

    def on_shutdown(self, state: Any) -> TransitionCallbackReturn:
        """Deactivate if active, release everything; the node is finalized."""
        self.lifecycle_failure = ""
        if state.label == "active":
            try:
                self.deactivate()
            except Exception as exc:  # shutting down all the same
                self.get_logger().warning(f"deactivate during shutdown: {type(exc).__name__}: {exc}")
        self._release_all()
        self.get_logger().info("shut down (finalized)")
        return super().on_shutdown(state)

    def on_error(self, state: Any) -> TransitionCallbackReturn:
        """A transition raised past its callback: release everything and return to unconfigured."""
        self._release_all()
        return SUCCESS

    def _release_all(self) -> None:
        """release(), then destroy the entities configure created and forget its parameters."""
        self.configured = False
        try:
            self.release()
        except Exception as exc:  # releasing must go on: the rest still has to be freed
            self.get_logger().error(f"release failed: {type(exc).__name__}: {exc}")
        before = self._before
        if before is None:
            return
        self._before = None
        for timer in set(self.timers) - before.timers:
            self.destroy_timer(timer)
        for sub in set(self.subscriptions) - before.subscriptions:
            self.destroy_subscription(sub)
        for pub in set(self.publishers) - before.publishers:
            self.destroy_publisher(pub)
        for client in set(self.clients) - before.clients:
            self.destroy_client(client)
        for service in set(self.services) - before.services:
            self.destroy_service(service)
        for waitable in set(self.waitables) - before.waitables:
            self.remove_waitable(waitable)
            destroy = getattr(waitable, "destroy", None)
            if destroy is not None:
                destroy()
        for callback in list(self._on_set_parameters_callbacks):
            if callback not in before.parameter_callbacks:
                self.remove_on_set_parameters_callback(callback)
        forget_parameters(self, set(self._parameters) - before.parameters)
        self._managed_entities = {e for e in self._managed_entities if e in before.publishers}

    def close(self) -> None:
        """Release everything (the process ends: SIGINT or SIGTERM, or after a shutdown transition)."""
        if self.configured or self._before is not None:
            self._release_all()


#: how long an unanswered query waits before it is asked again (LifecycleClient._query)
QUERY_RETRY_S = 2.0


def spin_once_unless_shut_down(executor, context, timeout_s: float) -> bool:
    """One ``executor.spin_once``; False when SIGINT or SIGTERM shut the context down under the callback it ran.

    rclpy's signal handler ends the context at once, so a timer already running (the diagnostics' publish)
    then fails with "publisher's context is invalid": the process is ending, not failing, and no traceback
    should say otherwise. Any other exception, or one while the context is still valid, is raised.
    """
    try:
        executor.spin_once(timeout_sec=timeout_s)
    except Exception:
        if context.ok():
            raise
        return False
    return True


def spin_managed(node: ManagedNode) -> None:
    """Serve a managed node's executor (services, timers, transitions) until the context ends or it is finalized."""
    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    context = node.context
    try:
        while context.ok() and not node.finalized:
            if not spin_once_unless_shut_down(executor, context, 0.1):
                return
        if node.finalized:
            # the answer to the shutdown request is on its way: a moment for the middleware to deliver it
            end = time.monotonic() + FINALIZED_LINGER_S
            while context.ok() and time.monotonic() < end:
                if not spin_once_unless_shut_down(executor, context, 0.05):
                    return
    finally:
        executor.remove_node(node)


# ---------------------------------------------------------------------------------------------------- client

class LifecycleError(RuntimeError):
    """A node that does not answer, or a transition it does not know; the message says which."""


class NoAnswer(LifecycleError):
    """A node whose service is there but did not answer a call in time."""


#: /rosout as nodes publish it (reliable, transient local with a depth of 1000 in Jazzy)
_QOS_ROSOUT = QoSProfile(depth=100, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)


@dataclass(frozen=True)
class TransitionResult:
    """The answer to a transition: whether it succeeded, the state after it, and the node's reasons if not."""

    success: bool
    state: str
    reasons: tuple[str, ...] = ()


class LifecycleClient:
    """Calls the lifecycle services of other nodes from a node of its own (``ros2 lifecycle``'s side).

    ``node`` is any rclpy node in a context of the caller's; the client spins it while it waits.
    Node names are full names (``/controller``) or bare ones (``controller``, taken as ``/controller``).
    ``timeout_s`` bounds the wait for a node's services and for the queries, ``transition_timeout_s``
    the wait for a transition's answer.
    """

    def __init__(self, node: Any, timeout_s: float = 10.0, transition_timeout_s: float = TRANSITION_TIMEOUT_S):
        self.node = node
        self.timeout_s = timeout_s
        self.transition_timeout_s = transition_timeout_s
        self._clients: dict[tuple[str, str], Any] = {}
        self._executor = SingleThreadedExecutor(context=node.context)
        self._executor.add_node(node)
        self._logs: list[Log] = []
        self._rosout = node.create_subscription(Log, "/rosout", self._logs.append, _QOS_ROSOUT)

    @staticmethod
    def full_name(name: str) -> str:
        """``/name`` for a bare node name."""
        return name if name.startswith("/") else f"/{name}"

    def _client(self, node_name: str, service: str, srv_type: Any) -> Any:
        key = (node_name, service)
        if key not in self._clients:
            self._clients[key] = self.node.create_client(srv_type, f"{self.full_name(node_name)}/{service}")
        return self._clients[key]

    def _call(self, node_name: str, service: str, srv_type: Any, request: Any, timeout_s: float | None = None,
              ready_timeout_s: float | None = None) -> Any:
        client = self._client(node_name, service, srv_type)
        deadline = time.monotonic() + (self.timeout_s if ready_timeout_s is None else ready_timeout_s)
        while not client.service_is_ready():
            if time.monotonic() > deadline:
                raise LifecycleError(f"{self.full_name(node_name)}: no {service} service (is the node running, "
                                     "and is it a managed node?)")
            self._executor.spin_once(timeout_sec=0.05)
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout_s
        future = client.call_async(request)
        while not future.done():
            if time.monotonic() > deadline:
                raise NoAnswer(f"{self.full_name(node_name)}/{service}: no answer within {timeout_s:g} s")
            self._executor.spin_once(timeout_sec=0.05)
        return future.result()

    def _query(self, node_name: str, service: str, srv_type: Any, request: Any, timeout_s: float | None = None,
               ready_timeout_s: float | None = None) -> Any:
        """A call that changes nothing (get_state, get_available_transitions), asked again every QUERY_RETRY_S.

        Just after discovery a server can answer before it has matched the client's response reader; Fast DDS
        then drops the answer ("failed to send response (timeout): client will not receive response", see
        ros2/rclcpp#2760) and the call would wait its whole timeout for nothing. A query can simply be repeated.
        """
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout_s
        ready_deadline = time.monotonic() + (self.timeout_s if ready_timeout_s is None else ready_timeout_s)
        while True:
            ready_left = max(ready_deadline - time.monotonic(), 0.0)
            try:
                return self._call(node_name, service, srv_type, request,
                                  timeout_s=max(min(QUERY_RETRY_S, deadline - time.monotonic()), 0.05),
                                  ready_timeout_s=ready_left)
            except NoAnswer:  # (no such service at all is another LifecycleError: asking again cannot help)
                if time.monotonic() >= deadline:
                    raise NoAnswer(f"{self.full_name(node_name)}/{service}: no answer within {timeout_s:g} s") from None
                ready_deadline = max(ready_deadline, time.monotonic())  # the service was there: it still is

    def wait_for(self, node_name: str, timeout_s: float) -> None:
        """Block until the node's lifecycle services are up and answer (LifecycleError after timeout_s)."""
        self._query(node_name, "get_state", GetState, GetState.Request(), timeout_s=timeout_s,
                    ready_timeout_s=timeout_s)

    def get_state(self, node_name: str) -> str:
        """The label of the node's current state."""
        return self._query(node_name, "get_state", GetState, GetState.Request()).current_state.label

    def available_transitions(self, node_name: str) -> list[tuple[str, str]]:
        """(transition label, goal state label) of every transition the node's current state offers."""
        answer = self._query(node_name, "get_available_transitions", GetAvailableTransitions,
                             GetAvailableTransitions.Request())
        return [(t.transition.label, t.goal_state.label) for t in answer.available_transitions]

    def change_state(self, node_name: str, transition: str, timeout_s: float | None = None) -> TransitionResult:
        """Trigger ``transition`` (configure, activate, deactivate, cleanup, shutdown, or a label the node offers).

        A refused transition comes back with success False and the node's warning and error lines
        logged during the call (its reasons); a transition the current state does not offer is refused
        by the node itself.
        """
        name = self.full_name(node_name)
        request = ChangeState.Request()
        request.transition.label = transition  # the node resolves it against its current state
        self._logs.clear()
        answer = self._call(node_name, "change_state", ChangeState, request,
                            self.transition_timeout_s if timeout_s is None else timeout_s)
        if answer.success and transition == "shutdown":
            return TransitionResult(True, "finalized")  # the process ends: nothing left to ask
        state = self.get_state(node_name)
        reasons: tuple[str, ...] = ()
        if not answer.success:
            # the node's log lines of the call reach /rosout asynchronously: a moment to let them in
            end = time.monotonic() + 0.3
            while time.monotonic() < end:
                self._executor.spin_once(timeout_sec=0.05)
            node_key = name.lstrip("/").replace("/", ".")
            reasons = tuple(log.msg for log in self._logs
                            if log.level >= _LOG_WARN and log.name.endswith(node_key.split(".")[-1]))
            if not reasons:
                reasons = (f"transition {transition!r} not possible from {state}",)
        return TransitionResult(bool(answer.success), state, reasons)

    def managed_nodes(self, wait_s: float = 1.0) -> list[str]:
        """The full names of the nodes that offer a lifecycle change_state service (after wait_s of discovery)."""
        end = time.monotonic() + wait_s
        while time.monotonic() < end:
            self._executor.spin_once(timeout_sec=0.05)
        found = []
        for service, types in self.node.get_service_names_and_types():
            if service.endswith("/change_state") and "lifecycle_msgs/srv/ChangeState" in types:
                found.append(service.rsplit("/change_state", 1)[0] or "/")
        return sorted(found)

    def bring_up(self, configure: Sequence[str], activate: Sequence[str], timeout_s: float | None = None) -> None:
        """Configure each node of ``configure``, then activate those of ``activate`` in order; LifecycleError on a
        refusal, naming the node and its reasons."""
        for name, transition in [*((n, "configure") for n in configure), *((n, "activate") for n in activate)]:
            result = self.change_state(name, transition, timeout_s)
            if not result.success:
                raise LifecycleError(f"{self.full_name(name)}: {transition} refused: {'; '.join(result.reasons)}")

    def take_down(self, names: Sequence[str], timeout_s: float | None = None) -> dict[str, str]:
        """Deactivate each active node of ``names`` in order; {name: problem} of those that failed or did not answer."""
        problems = {}
        for name in names:
            try:
                if self.get_state(name) == "active":
                    result = self.change_state(name, "deactivate", timeout_s)
                    if not result.success:
                        problems[name] = "; ".join(result.reasons)
            except LifecycleError as exc:
                problems[name] = str(exc)
        return problems

    def close(self) -> None:
        """Destroy the clients and the /rosout subscription (the node stays the caller's)."""
        for client in self._clients.values():
            self.node.destroy_client(client)
        self._clients.clear()
        self.node.destroy_subscription(self._rosout)
        self._executor.remove_node(self.node)
        self._executor.shutdown()
