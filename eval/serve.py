"""`ravel-serve`: serve a checkpoint (the bundled fixture-size one by default) to openpi clients.

    ravel-serve [CHECKPOINT] --mode sync|rolling [--design threads|interleaved] [--port 8000]

sync: each request gets a chunk of H actions, as openpi's server. rolling: each request is one
control tick and gets the next slot's h actions while the VLM context refreshes in the
background. Binds 127.0.0.1 unless --host says otherwise; answers GET /healthz.
"""

from __future__ import annotations

import argparse
import logging

from eval.policy_args import add_policy_arguments, load_policy_from_args
from ravel_jax.models.serving import ATTENTION_IMPLEMENTATIONS


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="ravel-serve", description=__doc__.splitlines()[0])
    add_policy_arguments(parser)
    parser.add_argument("--mode", choices=["sync", "rolling"], default="sync")
    parser.add_argument("--design", choices=["threads", "interleaved"], default="threads")
    parser.add_argument(
        "--pieces", type=int, default=4,
        help="rolling: prefill pieces (interleaved: one per tick; threads: the worker's units)",
    )
    parser.add_argument(
        "--layout", choices=["serving", "stacked"], default="serving",
        help="rolling: weight layout (serving: fused and unrolled, faster on a GPU; stacked: "
        "openpi's arrays, its numerics bit for bit)",
    )
    parser.add_argument(
        "--attention", choices=ATTENTION_IMPLEMENTATIONS, default="xla",
        help="rolling: attention kernels (xla: openpi's numerics; cudnn: fused; pallas: the action "
        "expert's cached attention; pallas_layers: its whole cached layers, with --layout "
        "serving; all but xla NVIDIA GPUs only)",
    )
    parser.add_argument(
        "--balance", choices=["flops", "measured"], default="measured",
        help="rolling: cut the prefill pieces by FLOPs or by unit times measured at start-up",
    )
    parser.add_argument(
        "--modulation", choices=["dense", "table"], default="dense",
        help="rolling: read the adaRMS modulations from their weights (dense) or from a table "
        "precomputed per slot time and offset (pi0.5 only)",
    )
    parser.add_argument(
        "--actions-per-slot", type=int,
        help="rolling: h (default: the checkpoint's ravel.json, else 1)",
    )
    parser.add_argument("--control-hz", type=float, default=30.0, help="rolling: rate p counts in")
    parser.add_argument("--delta0", type=float, default=0.0, help="rolling: temporal-offset bias")
    parser.add_argument(
        "--max-offset", type=int, default=30,
        help="rolling: hold the last action once the context is this many control steps old",
    )
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument("--max-request-mb", type=float, default=32.0)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")

    from ravel_jax.runtime import RuntimeConfig
    from ravel_jax.serving import policy_server

    policy = load_policy_from_args(args)
    runtime_config = RuntimeConfig(
        control_hz=args.control_hz,
        delta0=args.delta0,
        max_offset=args.max_offset,
        design=args.design,
    )
    server = policy_server(
        policy,
        args.mode,
        runtime_config=runtime_config,
        actions_per_slot=args.actions_per_slot,
        pieces=args.pieces,
        layout=args.layout,
        attention=args.attention,
        balance=args.balance,
        modulation=args.modulation,
        host=args.host,
        port=args.port,
        max_request_bytes=int(args.max_request_mb * 1024 * 1024),
    )
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        logging.getLogger("ravel-serve").info("interrupted; shutting down")
    finally:
        server.close()


if __name__ == "__main__":
    main()
