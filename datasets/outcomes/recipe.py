"""The ``outcomes/grasps`` dataset: where ``example/GraspLearning`` keeps the grasp outcomes
robots report. It starts empty, with no version: the first report makes version 1.

    python datasets/outcomes/recipe.py [--url URL] [--if-missing]
"""

from __future__ import annotations

import argparse
import sys

import brass
from brass.errors import BrassError

NAME = "outcomes/grasps"


def build(url: str | None) -> str:
    dataset = brass.connect_to_dataset(NAME, url=url)
    info = dataset.create()
    return f"{NAME}: {'exists' if info.get('latest') else 'ready'} (writable by its calls)"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--url", help="gateway URL (default $BRASS_URL or http://127.0.0.1:8888)")
    parser.add_argument("--if-missing", action="store_true", help="(creating is idempotent)")
    args = parser.parse_args(argv)
    try:
        print(build(args.url), flush=True)
    except (BrassError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
