"""``python -m brass_worker.describe TARGET``: print the spec and launch description of the
service at ``TARGET`` (``FILE.py[:Class]`` or ``module[:Class]``) as JSON. ``brass images
build`` runs it inside a freshly built image, so what is registered is what the image holds."""

from __future__ import annotations

import json
import sys

from brass.loading import describe_target


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m brass_worker.describe FILE.py[:Class]", file=sys.stderr)
        return 2
    try:
        described = describe_target(args[0])
    except Exception as exc:  # the image holds no loadable service: say why, in one line
        print(f"describe: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(described))
    return 0


if __name__ == "__main__":
    sys.exit(main())
