"""Run ``worldagen study STUDY.yaml --backend ray`` on the toy env and SIGKILL this driver once a cell file is written.

Not a test module: ``tests/app/test_study_ray.py`` starts it as ``python _study_ray_kill.py STUDY.yaml ADDRESS
ARMING_DIR``, joining the test's Ray cluster at ``ADDRESS`` (its workers get the toy env, ``_ray_toy.register``).
"""

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
# the checkout under test first
sys.path[:0] = [str(HERE.parents[1]), str(HERE), str(HERE.parent / "train"), str(HERE.parent / "acting")]

from _pretrain_kill import die  # noqa: E402
import _ray_toy  # noqa: E402

if __name__ == "__main__":
    study, address, arming = sys.argv[1:]
    _ray_toy.register()  # the driver's own registry
    _ray_toy.ray_init(Path(arming), address=address)
    from worldagen_rl.app import study as study_mod

    write_cell = study_mod._write_cell

    def write_then_die(*args, **kwargs):
        write_cell(*args, **kwargs)
        die()  # the driver dies with one cell written and the other still running on its worker

    study_mod._write_cell = write_then_die
    from worldagen_rl.cli import main

    sys.exit(main(["study", study, "--backend", "ray"]))
