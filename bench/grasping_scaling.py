"""The fan-out's speedup curve: C3 shape analysis of the parts (and, with --pose, 10,000
simulated poses) with the work split over 1, 2, 4, ... workers of ``example/Grasping``.

    python bench/grasping_scaling.py [--workers 1,2,4,8] [--perturbations 100] [--pose]

It starts as many workers as the largest count asks for; on a machine with fewer cores than
workers the curve flattens at the core count. Prints time and speedup per worker count.
"""

from __future__ import annotations

import argparse
import time

import grasping  # bench/grasping.py: the parts and configurations


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workers", default="1,2")
    parser.add_argument("--perturbations", type=int, default=100)
    parser.add_argument("--pose", action="store_true", help="time 10,000 poses instead")
    args = parser.parse_args()
    counts = sorted({int(w) for w in args.workers.split(",")})
    with grasping.grasping_cluster(max(counts)) as proxy:
        part = grasping.parts()["tape_dispenser"]
        times = {}
        for workers in counts:
            began = time.perf_counter()
            if args.pose:
                proxy.analyzePoseUncertainty(
                    part["polygon"],
                    [0.0, 1.0],
                    position_std=1.0,
                    orientation_std=20.0,
                    samples=10_000,
                    workers=workers,
                )
            else:
                for each in grasping.parts().values():
                    proxy.analyzeShapeUncertainty(
                        **grasping.part_args(each),
                        **grasping.SHAPE,
                        **grasping.config("C3"),
                        perturbations=[args.perturbations],
                        workers=workers,
                    )
            times[workers] = time.perf_counter() - began
            print(
                f"{workers} workers: {times[workers]:.2f} s, "
                f"speedup {times[counts[0]] / times[workers]:.2f}x",
                flush=True,
            )


if __name__ == "__main__":
    main()
