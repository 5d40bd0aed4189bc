"""The ``parts/brackets`` dataset: the 2-D parts of the grasping service, from the JSON files
beside this recipe (12 bracket-like parts, the 4 tolerancing test parts, and parts drawn
after the dissertation's figures, named for them).

    python datasets/parts/recipe.py [--url URL] [--if-missing]

Each part is ``/<name>.json``: ``{"name", "description", "polygon": [[x, y], ...]}`` in part
units, counter-clockwise, plus ``center_of_mass`` where it is not the centroid and
``tested_edge`` for the tolerancing parts. Then it snapshots a version.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import brass
from brass.errors import BrassError

HERE = Path(__file__).resolve().parent
NAME = "parts/brackets"


def files() -> dict[str, Path]:
    """Dataset path -> local file."""
    return {f"/{path.name}": path for path in sorted((HERE / "brackets").glob("*.json"))}


def build(url: str | None, if_missing: bool) -> str:
    return brass.connect_to_dataset(NAME, url=url).publish(files(), if_missing)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--url", help="gateway URL (default $BRASS_URL or http://127.0.0.1:8888)")
    parser.add_argument("--if-missing", action="store_true", help="skip if the dataset exists")
    args = parser.parse_args(argv)
    try:
        print(build(args.url, args.if_missing), flush=True)
    except (BrassError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
