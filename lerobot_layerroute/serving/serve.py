"""``lerobot-layerroute-serve``: serve a checkpoint over WebSocket (schemas: :mod:`.server`, :mod:`.protocols`).

::

    lerobot-layerroute-serve --checkpoint outputs/train/checkpoints/last/pretrained_model \\
        --host 127.0.0.1 --port 8000 --device cpu [--protocol openpi|starvla|vla-eval] \\
        [--profile libero|simplerenv-widowx|simplerenv-google] [--dtype bfloat16] [--compile]
        [--norm-source NAME]   # a mixture checkpoint: the default statistics group of requests

StarVLA's own evaluator clients (SimplerEnv ``ModelClient``, RoboCasa-GR1 ``PolicyWarper``)
take ``--protocol starvla`` and **no** ``--profile``: they convert the raw actions themselves
and name their statistics group per request (``unnorm_key``). ``--profile simplerenv-*`` is
for clients that expect the simulator's conventions from the server (vla-eval's SimplerEnv).

Warms up (``--warmup``), then binds and prints ``[serve] listening on ws://HOST:PORT``
(``--port 0`` picks a free port); until then connections are refused, so clients that retry a
refused connection (StarVLA's, openpi's) connect once it is ready. Serves until interrupted
(Ctrl-C / SIGTERM).
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path


def _parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    from .inputs import RESIZE_MODES, STATE_ENCODINGS
    from .policy import DTYPES
    from .profiles import profile_names
    from .protocols import protocol_names, protocol_summary

    parser = argparse.ArgumentParser(
        prog="lerobot-layerroute-serve",
        description="Serve a LeRobot policy checkpoint (pi05_layerroute, starvla_layerroute, ...) "
        "over WebSocket to openpi clients, StarVLA's evaluators or vla-eval.",
    )
    parser.add_argument("--checkpoint", type=Path, required=True, help="a pretrained_model directory")
    parser.add_argument("--host", default="127.0.0.1", help="bind address (default: 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8000, help="TCP port; 0 picks a free one (default: 8000)")
    parser.add_argument("--device", default="cpu", help="torch device (default: cpu)")
    parser.add_argument(
        "--dtype",
        choices=DTYPES,
        default="float32",
        help="inference precision (bfloat16: the policy's own mode where it has one, else autocast)",
    )
    parser.add_argument(
        "--compile",
        action="store_true",
        help="torch.compile the denoising step (CUDA graphs on cuda: mode reduce-overhead)",
    )
    parser.add_argument(
        "--warmup",
        type=int,
        default=2,
        help="inferences run before the port is bound: nothing listens (connections are refused, "
        "/healthz too) until they are done (default: 2)",
    )
    names = protocol_names()
    parser.add_argument(
        "--protocol",
        choices=names,
        default=names[0],
        help="wire protocol (default: %(default)s): "
        + "; ".join(f"{name}: {protocol_summary(name)}" for name in names),
    )
    parser.add_argument(
        "--max-frame-bytes",
        type=int,
        default=None,
        help="largest request frame read; a larger one closes its connection (code 1009). Default: "
        "derived from the checkpoint's features (every camera as float32 up to 512x512, x2)",
    )
    parser.add_argument(
        "--seed",
        type=int,
        default=None,
        help="reseed torch before every chunk so that answers depend on the observation only",
    )
    parser.add_argument(
        "--max-batch-size",
        type=int,
        default=None,
        help="observations per inference: vla-eval batches sessions up to this (default 1); starvla "
        "accepts up to this many examples per request (default 16); the frame limit grows with it",
    )
    parser.add_argument(
        "--resize",
        choices=RESIZE_MODES,
        default="pad",
        help="frames of another size: resize-with-pad as openpi/pi0.5 (default) or a plain stretch",
    )
    parser.add_argument(
        "--camera-map",
        default=None,
        metavar="SENDER=CHECKPOINT_KEY[,...]",
        help="rename the sender's image keys, e.g. observation/image=observation.images.top",
    )
    parser.add_argument(
        "--state-key", default=None, help="the sender's key for observation.state, e.g. observation/state"
    )
    parser.add_argument(
        "--state-encoding",
        choices=STATE_ENCODINGS,
        default="raw",
        help="raw (default; the network's own encoding is also recognised by its size) or sincos: the "
        "client sends the sine and cosine of each joint the checkpoint selects, per part, as StarVLA's "
        "RoboCasa-GR1 PolicyWarper does (for a pi05_layerroute GR1 checkpoint, which encodes no sines)",
    )
    parser.add_argument(
        "--profile",
        choices=profile_names(),
        default=None,
        help="a benchmark's observation/action conventions applied by the server, for clients that "
        "expect them (vla-eval's SimplerEnv: simplerenv-*); not for StarVLA's own evaluators, which "
        "convert actions themselves (lerobot_layerroute.serving.profiles)",
    )
    parser.add_argument(
        "--norm-source",
        default=None,
        metavar="NAME",
        help="a checkpoint trained on a mixture (--dataset.mixture): the default statistics group "
        "(StarVLA's unnorm_key) of requests that name none; without it a checkpoint of several groups "
        "starts too, and each request names its group (the only group is the default)",
    )
    parser.add_argument(
        "--profile-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a profile option, e.g. rotation=axis_angle, flip=none, sticky_repeat=15 (repeatable)",
    )
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = _parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from .inputs import InputOptions, parse_camera_map
    from .policy import ServedPolicy
    from .profiles import make_profile, parse_profile_options
    from .protocols import ServeOptions, protocol_factory

    try:
        inputs = InputOptions(
            resize=args.resize,
            camera_map=parse_camera_map(args.camera_map),
            state_key=args.state_key,
            state_encoding=args.state_encoding,
        )
        profile = make_profile(args.profile, parse_profile_options(args.profile_option))
        policy = ServedPolicy(
            args.checkpoint,
            device=args.device,
            seed=args.seed,
            dtype=args.dtype,
            compile_step=args.compile,
            inputs=inputs,
            profile=profile,
            norm_source=args.norm_source,
        )
    except (FileNotFoundError, ValueError) as e:
        print(f"lerobot-layerroute-serve: {e}", file=sys.stderr)
        return 2
    options = ServeOptions(
        host=args.host,
        port=args.port,
        warmup=args.warmup,
        max_frame_bytes=args.max_frame_bytes,
        max_batch_size=args.max_batch_size,
    )
    try:  # the protocol's own factory reads its options (issue 22: no protocol names here)
        service = protocol_factory(args.protocol)(policy, options)
    except (ImportError, ValueError) as e:  # a bad option, or an optional extra missing
        print(f"lerobot-layerroute-serve: {e}", file=sys.stderr)
        return 2
    return service.run()


if __name__ == "__main__":
    sys.exit(main())
