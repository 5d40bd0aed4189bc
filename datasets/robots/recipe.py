"""Robot datasets from the ``example-robot-data`` wheel, and two planar robots shipped here.

    python datasets/robots/recipe.py                   # PR2, Panda, UR5, PlanarArm, PointRobot
    python datasets/robots/recipe.py --robot Z1 --urdf z1_description/urdf/z1.urdf [--decompose]
    python datasets/robots/recipe.py --list            # the wheel's robot folders

Each dataset holds the URDF at ``/model``, the SRDF at ``/srdf`` (where the robot has one),
every mesh the URDF names under ``/packages/<package>/...`` (so ``package://`` paths resolve
with ``packages/`` as the package directory) and, where the names differ from the SRDF's,
``/manipulators`` (JSON aliases) and, at ``/collision``, the convex pieces of its collision
meshes (``services/trajopt/decomposition.py``: computed once here for the robots above, with
``--decompose`` for a new one; CoACD takes seconds to minutes). Then it snapshots a version.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import sysconfig
from pathlib import Path
from typing import Any

import brass
from brass.errors import BrassError

#: The known robots: URDF and SRDF paths inside the wheel's ``robots/`` folder.
ROBOTS: dict[str, dict[str, Any]] = {
    "PR2": {
        "urdf": "pr2_description/urdf/pr2.urdf",
        "srdf": "pr2_description/srdf/pr2.srdf",
        # The original Brass names, with the tool frame between the fingers as the tip.
        "manipulators": {
            "rightarm": {"group": "right_arm", "tip": "r_gripper_tool_frame"},
            "leftarm": {"group": "left_arm", "tip": "l_gripper_tool_frame"},
        },
        "collision": "collision/PR2.npz",
    },
    "Panda": {
        "urdf": "panda_description/urdf/panda.urdf",
        "srdf": "panda_description/srdf/panda.srdf",
        "collision": "collision/Panda.npz",
    },
    "UR5": {
        "urdf": "ur_description/urdf/ur5_robot.urdf",
        "srdf": "ur_description/srdf/ur5.srdf",  # only its disabled pairs: no groups
        "collision": "collision/UR5.npz",
    },
    # Planar robots for the web demo, shipped beside this recipe (no meshes, no SRDF).
    "PlanarArm": {"urdf": "planar/PlanarArm.urdf", "local": True},
    "PointRobot": {"urdf": "planar/PointRobot.urdf", "local": True},
}
HERE = Path(__file__).resolve().parent
PACKAGE = "example-robot-data"
_MESH = re.compile(r'filename="package://([^/"]+)/([^"]+)"')


def robots_root() -> Path:
    """The wheel's ``share/example-robot-data/robots`` folder."""
    override = os.environ.get("EXAMPLE_ROBOT_DATA_DIR")
    candidates = [Path(override)] if override else []
    for key in ("purelib", "platlib", "data"):
        base = Path(sysconfig.get_paths()[key])
        candidates += [
            base / "cmeel.prefix/share/example-robot-data/robots",
            base / "share/example-robot-data/robots",
        ]
    candidates += [Path(p) / "cmeel.prefix/share/example-robot-data/robots" for p in sys.path]
    for candidate in candidates:
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError("example-robot-data is not installed: pip install example-robot-data")


def files_of(robot: dict[str, Any], root: Path) -> dict[str, Path | bytes]:
    """Dataset path -> local file (or bytes) for one robot."""
    urdf = (HERE if robot.get("local") else root) / robot["urdf"]
    files: dict[str, Path | bytes] = {"/model": urdf}
    if robot.get("srdf"):
        files["/srdf"] = root / robot["srdf"]
    if robot.get("manipulators"):
        files["/manipulators"] = json.dumps(robot["manipulators"], indent=1).encode()
    collision = robot.get("collision")
    if collision is not None:
        files["/collision"] = collision if isinstance(collision, bytes) else HERE / collision
    for package, relative in sorted(set(_MESH.findall(urdf.read_text()))):
        if package != PACKAGE:
            raise ValueError(f"{urdf}: mesh in unknown package {package!r}")
        # package://example-robot-data/robots/... lives under the wheel's robots/ folder
        local = root.parent / relative
        if not local.is_file():
            raise FileNotFoundError(f"{urdf} names a missing mesh {relative}")
        files[f"/packages/{package}/{relative}"] = local
    return files


def decompose(urdf: Path) -> bytes:
    """The convex pieces of a URDF's collision meshes, as the trajopt service reads them."""
    import importlib.util

    import pinocchio as pin

    path = HERE.parent.parent / "services" / "trajopt" / "decomposition.py"
    spec = importlib.util.spec_from_file_location("decomposition", path)
    module = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    spec.loader.exec_module(module)  # type: ignore[union-attr]
    model = pin.buildModelFromUrdf(str(urdf))
    packages = [str(robots_root().parent.parent)]
    geometry = pin.buildGeomFromUrdf(model, str(urdf), pin.GeometryType.COLLISION, packages)
    print(f"decomposing the collision meshes of {urdf.name} (CoACD) ...", flush=True)
    return bytes(module.save(module.build(geometry)))


def build(name: str, robot: dict[str, Any], url: str | None, if_missing: bool) -> str:
    dataset = brass.connect_to_dataset(f"robots/{name}", url=url)
    return dataset.publish(files_of(robot, robots_root()), if_missing)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--url", help="gateway URL (default $BRASS_URL or http://127.0.0.1:8888)")
    parser.add_argument("--robot", action="append", help="robot name (default: all known)")
    parser.add_argument("--urdf", help="URDF path inside the wheel's robots/, for a new robot")
    parser.add_argument("--srdf", help="SRDF path inside the wheel's robots/, for a new robot")
    parser.add_argument(
        "--decompose", action="store_true", help="for --urdf: ship its meshes' convex pieces"
    )
    parser.add_argument("--if-missing", action="store_true", help="skip datasets that exist")
    parser.add_argument("--list", action="store_true", help="list the wheel's robot folders")
    args = parser.parse_args(argv)
    try:
        if args.list:
            print("\n".join(sorted(p.name for p in robots_root().iterdir() if p.is_dir())))
            return 0
        robots = dict(ROBOTS)
        if args.urdf:
            if not args.robot or len(args.robot) != 1:
                parser.error("--urdf needs exactly one --robot NAME")
            robots[args.robot[0]] = {"urdf": args.urdf, "srdf": args.srdf}
            if args.decompose:
                robots[args.robot[0]]["collision"] = decompose(robots_root() / args.urdf)
        for name in args.robot or list(ROBOTS):
            if name not in robots:
                parser.error(f"unknown robot {name!r}; known: {', '.join(robots)} (or give --urdf)")
            print(build(name, robots[name], args.url, args.if_missing), flush=True)
    except (BrassError, OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
