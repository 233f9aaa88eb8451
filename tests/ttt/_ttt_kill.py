"""Run the toy TTT loop (``_toy_ttt``) into OUT and SIGKILL this very process at a chosen point.

Not a test module: ``tests/ttt/test_ttt_resume.py`` starts it as
``python _ttt_kill.py POINT K OUT``. The points (``K`` counts scenes from 1):

* ``mid_adapt``: inside scene ``K``'s adaptation (its exploration batch is in).
* ``after_adapter``: scene ``K``'s adapter file is saved, its result file is not.
* ``mid_result``: scene ``K``'s result file is written under its temporary name, not renamed.
* ``after_scene``: right after scene ``K``'s result file is in place.
* ``mid_report``: every scene is finished, ``ttt.json`` is written under its temporary name.
"""

import os
import signal
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
import _toy_ttt  # noqa: E402

from worldagen_rl.ttt import loop  # noqa: E402
from worldagen_rl.models.adapters import AdapterManager  # noqa: E402


def die() -> None:
    sys.stdout.flush()
    os.kill(os.getpid(), signal.SIGKILL)


def install(point: str, k: int) -> None:
    counts = {"adapt": 0, "save": 0, "scene": 0}
    if point == "mid_adapt":
        real_adapt = loop.adapt

        def adapt(*args, **kwargs):
            counts["adapt"] += 1
            if counts["adapt"] == k:
                die()
            return real_adapt(*args, **kwargs)

        loop.adapt = adapt
    elif point == "after_adapter":
        real_save = AdapterManager.save

        def save(self, *args, **kwargs):
            out = real_save(self, *args, **kwargs)
            counts["save"] += 1
            if counts["save"] == k:
                die()
            return out

        AdapterManager.save = save
    elif point in ("mid_result", "after_scene", "mid_report"):
        real_replace = os.replace

        def replace(src, dst):
            dst = Path(dst)
            is_scene = dst.parent.name == "scenes"
            if is_scene:
                counts["scene"] += 1
            if point == "mid_result" and is_scene and counts["scene"] == k:
                die()
            if point == "mid_report" and dst.name == "ttt.json":
                die()
            real_replace(src, dst)
            if point == "after_scene" and is_scene and counts["scene"] == k:
                die()

        os.replace = replace  # the loop writes its files through worldagen_rl.io.write_atomic
    else:
        raise SystemExit(f"unknown kill point {point!r}")


if __name__ == "__main__":
    point, k, out = sys.argv[1], int(sys.argv[2]), Path(sys.argv[3])
    torch.set_num_threads(1)
    install(point, k)
    parts = _toy_ttt.make_parts()
    results = loop.run_scenes(parts, _toy_ttt.settings(), out, progress=False)
    loop.write_report(results, out)
