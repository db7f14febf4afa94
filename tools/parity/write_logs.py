"""nuTruck's nuPlan writer on the parity scenes (run with nuTruck's venv): ``write_logs.py OUT SET``.

SET is ``nuscenes`` (the eight shipped nuScenes scenes), ``speed`` (the same with real speed limits,
``scenes.with_speed_limits``), ``ego-future`` (the same with the ego's record carried 8.5 s past the log's end,
``scenes.with_ego_future``: the LQR tracker's comparison over the whole window) or ``straight`` (the hand-made straight road, ``scenes.straight_road``).  The
files are what ``write_nuplan(scenes, OUT, strict=True)`` writes: one ``.db`` per scene, ``maps/``.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from scenes import nuscenes_scenes, straight_road, with_ego_future, with_speed_limits  # noqa: E402

from nutruck.scenario.nuplan_writer import write_nuplan  # noqa: E402

SETS = {
    "nuscenes": nuscenes_scenes,
    "speed": lambda: [with_speed_limits(s) for s in nuscenes_scenes()],
    "ego-future": lambda: [with_ego_future(s) for s in nuscenes_scenes()],
    "straight": lambda: [straight_road()],
}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out")
    p.add_argument("set", choices=sorted(SETS))
    args = p.parse_args(argv)
    out = Path(args.out)
    if out.exists():
        shutil.rmtree(out)
    written = write_nuplan(SETS[args.set](), out, strict=True)
    print(f"{out}: {sum(p.suffix == '.db' for p in written)} logs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
