"""``example/GraspLearning``: collective learning in the small, on a writable data resource.

Robots report how their grasps of a part went (``report``): each report is appended to the
part's log in the bound ``outcomes`` dataset, and becomes its next version. ``prior`` learns,
from every report any robot made, how likely each approach angle is to succeed: a Beta(1, 1)
prior per angle bin, updated by the reports in it, so the next robot starts from what all the
others found instead of from nothing (dissertation §3.4, "collective robot learning").
"""

from __future__ import annotations

import json
import math
import os
import re

import numpy as np

from brass import Bool, Float, Int, Service, String, data_resource, input, output
from brass.errors import InputError

#: Part names become file names: letters, digits, '-', '_' and '.'.
_PART = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,99}$")
#: The most angle bins ``prior`` splits the circle into.
MAX_BINS = 360


def _log_path(part: str) -> str:
    if not _PART.match(part):
        raise InputError("part", f"{part!r}: use letters, digits, '-', '_' and '.' (<= 100)")
    return f"/parts/{part}.jsonl"


@data_resource("outcomes", type="binary", mode="rw", default="outcomes/grasps")
class GraspLearning(Service):
    """Grasp outcomes reported by many robots, and the prior they teach."""

    @input(String, "part", doc="the part grasped, e.g. 'bracket-07'")
    @input(Float, "angle", doc="the approach angle, degrees")
    @input(Bool, "success", doc="whether the grasp held")
    @input(String, "robot", doc="who reports", default="")
    @output(Int, "reports", doc="reports on this part so far, this one included")
    def report(self, part: str, angle: float, success: bool, robot: str = "") -> int:
        """Append one grasp outcome to the part's log (a new version of the dataset)."""
        if not math.isfinite(angle):
            raise InputError("angle", "must be a finite number of degrees")
        path = self.data_resources["outcomes"].get_file_path_for(_log_path(part))
        record = {"angle": angle % 360.0, "success": bool(success), "robot": robot}
        with open(path, "a", encoding="utf-8") as log:
            log.write(json.dumps(record) + "\n")
        with open(path, encoding="utf-8") as log:
            return sum(1 for line in log if line.strip())

    @input(String, "part")
    @input(Int, "bins", doc="angle bins over the full circle", default=12)
    @output(Float[...], "angles", doc="each bin's centre, degrees")
    @output(Float[...], "success", doc="posterior mean success of each bin")
    @output(Int[...], "trials", doc="reports in each bin")
    @output(Float, "best_angle", doc="the centre of the bin most likely to succeed")
    @output(Int, "reports")
    def prior(self, part: str, bins: int = 12) -> tuple[np.ndarray, ...]:
        """What every report so far says about each approach angle of ``part``."""
        if not 1 <= bins <= MAX_BINS:
            raise InputError("bins", f"must be 1 to {MAX_BINS}, not {bins}")
        path = self.data_resources["outcomes"].get_file_path_for(_log_path(part))
        angles: list[float] = []
        wins: list[bool] = []
        if os.path.exists(path):
            with open(path, encoding="utf-8") as log:
                for line in log:
                    if line.strip():
                        record = json.loads(line)
                        angles.append(record["angle"])
                        wins.append(record["success"])
        width = 360.0 / bins
        index = (np.asarray(angles, dtype=float) // width).astype(int) % bins
        trials = np.bincount(index, minlength=bins)
        successes = np.bincount(index, weights=np.asarray(wins, dtype=float), minlength=bins)
        mean = (1.0 + successes) / (2.0 + trials)  # Beta(1, 1) updated by each bin's reports
        centres = (np.arange(bins) + 0.5) * width
        return centres, mean, trials, float(centres[int(np.argmax(mean))]), len(angles)
