"""``a4a-eval``: simulated evaluation against an a4a server. One subcommand so far, ``libero``."""

from __future__ import annotations

import argparse
import sys

from a4a.eval import libero as conv


def _libero_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "libero",
        help="run LIBERO suites through the server",
        description="Runs LIBERO episodes from the official initial states through an a4a server and writes a per-task "
        "success table (report.json, report.md) next to the resumable episodes.jsonl. See docs/libero.md.",
    )
    p.add_argument("--server", default="127.0.0.1:50051", help="a4a gRPC endpoint, host:port (default %(default)s)")
    p.add_argument("--token", default=None, help="bearer token, if the server requires one")
    p.add_argument(
        "--unnorm-key",
        default="",
        help="dataset statistics of multi-dataset models (GetModel: unnorm_keys; OpenVLA's LIBERO fine-tunes: "
        "libero_object_no_noops, ...; default: the model's default key)",
    )
    p.add_argument("--model", default="", help="model name (default: the server's first action model)")
    p.add_argument("--suite", default="libero_object", help="LIBERO suite (default %(default)s)")
    p.add_argument("--tasks", default="all", help='task ids, e.g. "0,3,5-7" (default: all tasks of the suite)')
    p.add_argument("--episodes", type=int, default=50, help="episodes per task, initial states 0..N-1 (default %(default)s)")
    p.add_argument("--max-steps", type=int, default=None, help="policy steps per episode (default: the suite's budget, libero_object 280)")
    p.add_argument(
        "--replan-steps",
        type=int,
        default=None,
        help="actions of each chunk executed before the next query (default per model family: pi0/pi05 5, openvla 1, "
        "openvla_oft 8, otherwise the whole chunk)",
    )
    p.add_argument("--num-envs", type=int, default=1, help="simulators in parallel, one process each (default %(default)s)")
    p.add_argument("--out", default="libero_results", help="results directory (default %(default)s); rerunning skips finished episodes")
    p.add_argument(
        "--camera",
        action="append",
        default=[],
        metavar="LIBERO=MODEL",
        help="feed a LIBERO camera (agentview, wrist) to a model camera; repeatable (default: agentview -> the model's "
        "first camera, wrist -> its second)",
    )
    p.add_argument("--resolution", type=int, default=conv.DEFAULT_RESOLUTION, help="simulator camera resolution (default %(default)s)")
    p.add_argument("--seed", type=int, default=conv.DEFAULT_SEED, help="env.seed before each episode (default %(default)s)")
    p.add_argument("--sampling-seed", type=int, default=None, help="seed the server's noise per query (default: unseeded)")
    p.add_argument("--gripper", choices=["auto", "raw", "openvla"], default="auto", help="gripper post-processing (default: by family)")
    p.add_argument("--resize", choices=["auto", "pad", "none"], default="auto", help="client-side image resize (default: by family)")
    p.add_argument("--render", choices=["on-query", "every-step"], default="on-query", help="when the cameras render (default %(default)s)")
    p.add_argument("--video", action="store_true", help="write an MP4 per episode into <out>/videos (renders every step)")
    p.add_argument("--timeout", type=float, default=120.0, help="deadline of one query, seconds (default %(default)s)")
    p.add_argument("--connect-timeout", type=float, default=60.0, help="how long to wait for the server (default %(default)s)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="a4a-eval", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    _libero_parser(sub)
    args = parser.parse_args(argv)
    if args.command == "libero":
        if args.episodes < 1 or args.num_envs < 1:
            parser.error("--episodes and --num-envs must be at least 1")
        from a4a.eval.runner import evaluate

        try:
            return evaluate(args)
        except ValueError as e:  # bad --camera / --tasks / --replan-steps, or a results file of another run
            print(f"a4a-eval: {e}", file=sys.stderr)
            return 2
    return 2


if __name__ == "__main__":
    sys.exit(main())
