# SPDX-License-Identifier: BSD-3-Clause
"""``flexbase-lifecycle``: ``ros2 lifecycle`` for the managed nodes (ros2cli is not on PyPI).

    flexbase-lifecycle get NODE              the node's current state
    flexbase-lifecycle set NODE TRANSITION   configure | activate | deactivate | cleanup | shutdown
    flexbase-lifecycle list NODE             the transitions its current state offers
    flexbase-lifecycle nodes                 the managed nodes on the ROS graph

Exit code 0 on success, 1 when the node refuses the transition (its reasons are printed), 2 when
the node does not answer. The ROS domain and discovery range come from the environment, as for
``ros2``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from flexbase_control.ros.lifecycle import TRANSITIONS, LifecycleClient, LifecycleError


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="flexbase-lifecycle", description="Inspect and change the life cycle "
                                     "state of managed nodes (as ros2 lifecycle does).")
    parser.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for a node (default %(default)s)")
    sub = parser.add_subparsers(dest="command", required=True)
    get = sub.add_parser("get", help="print the node's current state")
    get.add_argument("node")
    set_ = sub.add_parser("set", help="trigger a transition")
    set_.add_argument("node")
    set_.add_argument("transition", help=f"{' | '.join(TRANSITIONS)} (or a transition label the node offers)")
    list_ = sub.add_parser("list", help="the transitions the node's current state offers")
    list_.add_argument("node")
    sub.add_parser("nodes", help="the managed nodes on the ROS graph")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``flexbase-lifecycle``."""
    args = _parser().parse_args(argv)
    import rclpy

    context = rclpy.context.Context()
    rclpy.init(context=context, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    node = rclpy.create_node("flexbase_lifecycle_client", context=context, enable_rosout=False,
                             start_parameter_services=False)
    client = LifecycleClient(node, timeout_s=args.timeout)
    try:
        if args.command == "get":
            print(client.get_state(args.node))
        elif args.command == "list":
            for transition, goal in client.available_transitions(args.node):
                print(f"- {transition} [{goal}]")
        elif args.command == "nodes":
            for name in client.managed_nodes():
                print(name)
        else:
            result = client.change_state(args.node, args.transition)
            if not result.success:
                print(f"{client.full_name(args.node)}: {args.transition} refused (now {result.state})",
                      file=sys.stderr)
                for reason in result.reasons:
                    print(f"  {reason}", file=sys.stderr)
                return 1
            print(f"{args.transition}: done ({result.state})")
        return 0
    except LifecycleError as exc:
        print(f"flexbase-lifecycle: {exc}", file=sys.stderr)
        return 2
    finally:
        client.close()
        node.destroy_node()
        rclpy.try_shutdown(context=context)


if __name__ == "__main__":
    sys.exit(main())
