"""``gmd corpus generate``: write a generated corpus (``gmd.workers.generated``)."""

from __future__ import annotations

import json


def register(commands) -> None:
    corpus = commands.add_parser("corpus", help="generated corpora")
    kinds = corpus.add_subparsers(dest="corpus_command", required=True)
    generate = kinds.add_parser(
        "generate",
        help="write seeded, watertight meshes of controlled grasp difficulty",
        description="Write a generated corpus: objects made of primitives, their recipes "
        "(blob, handled, cup, lopsided, wide) and complexities in turn. The directory is a "
        "corpus for gmd run.",
    )
    generate.add_argument(
        "--kind",
        default="adversarial",
        help="adversarial (the default; longest side 10 cm) or realistic (the same shapes, "
        "footprint's short side 20-90 %% of the opening: run with --target-size 0)",
    )
    generate.add_argument("--count", type=int, required=True, help="objects to write")
    generate.add_argument("--seed", type=int, default=0)
    generate.add_argument("--out", required=True, help="directory to write")
    generate.set_defaults(handler=_cmd_corpus_generate)


def _cmd_corpus_generate(args) -> int:
    from gmd.workers.generated import MANIFEST, write_generated

    out = write_generated(args.kind, args.count, args.seed, args.out)
    recipes = json.loads((out / MANIFEST).read_text())["objects"]
    counts = {
        r: sum(o["recipe"] == r for o in recipes) for r in sorted({o["recipe"] for o in recipes})
    }
    print(json.dumps({"corpus": str(out.resolve()), "objects": len(recipes), "recipes": counts}))
    return 0
